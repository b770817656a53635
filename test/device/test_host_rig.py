"""The session against the virtual device over a pty: a reset mid-run, steps lost or not.

The device's loop runs in a thread of this process (``ThreadRig``); what it did is read
from its own state (its mode, CONFIG, resets, the motor's steps). Waits are seconds long:
the machine is shared and not real-time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import logging
import time

import pytest
from rig_tools import ThreadRig

from cip_ros.core.config import EncoderConfig, from_flat, StepperConfig
from cip_ros.core.records import EncoderCounts, PlantState
from cip_ros.core.sensors import Encoders
from cip_ros.core.stepper import StepperDriver
from cip_ros.device.protocol import DeviceMode, Status
from cip_ros.device.session import RigSession

WAIT_S = 15.0
AT_REST = PlantState(0.0, 0.0, 0.0, 0.0)


@pytest.fixture
def rigs() -> Iterator[Callable[..., ThreadRig]]:
    made: list[ThreadRig] = []

    def make(*args: object, **kwargs: object) -> ThreadRig:
        made.append(ThreadRig(*args, **kwargs))  # type: ignore[arg-type]
        return made[-1]
    yield make
    for rig in made:
        rig.close()


def _session(path: str) -> RigSession:
    return RigSession(from_flat({'mode': 'realtime', 'rig.port': path, 'rig.lost_after_s': 1.0,
                                 'rig.reply_timeout_s': 2.0, 'rig.command_timeout_s': 0.2}))


class Loop:
    """Pumps the session and answers each sample as the stepper driver would.

    ``positions`` feeds the calibrated cart position of every sample back, as the encoder
    driver's ``joint_states`` do; ``skip`` samples go unanswered (a host stall).
    """

    def __init__(self, session: RigSession, accel: Callable[[int], float]) -> None:
        self.session = session
        self.accel = accel
        self.driver = StepperDriver(StepperConfig(), 0.001)
        self.encoders = Encoders(EncoderConfig())
        self.k = 0
        self.skip = range(0)
        self.events: list[tuple[int, str]] = []

    def run(self, until: Callable[[], bool]) -> None:
        deadline = time.monotonic() + WAIT_S
        session = self.session
        while not until():
            assert time.monotonic() < deadline, 'the session did not get there in time'
            time.sleep(0.0002)
            for sample in session.pump():
                self.k += 1
                position = self.encoders.to_positions(EncoderCounts(
                    sample.cart_counts, sample.pendulum_counts)).cart_position_m
                session.position_sample(sample.stamp_ns, position)
                if self.k in self.skip:
                    continue
                out = self.driver.command(self.accel(self.k))
                session.command(sample.stamp_ns, out.step_rate_hz, out.total_microsteps)
            self.events.extend(session.events)
            session.events.clear()
            assert session.failure is None, session.failure


def test_a_reset_mid_run_stops_the_loop_and_the_handshake_runs_again(
        rigs: Callable[..., ThreadRig]) -> None:
    rig = rigs(AT_REST, hold=False)
    session = _session(rig.path)
    try:
        session.connect()
        session.arm()
        session.streaming = True
        loop = Loop(session, lambda k: 3.0 if k < 150 else -3.0)
        loop.run(lambda: rig.core.steps_total > 500)
        rig.rig.reset_requested = True  # the device's watchdog
        loop.run(lambda: session.reset is not None)
        assert not session.streaming and session.failure is None
        assert rig.core.resets == 1 and not rig.core.configured
        assert session.command(0, 0.0, 0) == 'the bridge is not active'
        done, outcome = session.reconnect()
        assert done, outcome
        assert 'handshake again' in outcome and 'activate to arm again' in outcome
        assert rig.core.configured and rig.core.mode == DeviceMode.DISARMED
        state = session.state
        assert state is not None and state.status & Status.CONFIGURED
        assert not state.status & Status.OUTPUTS_ENABLED  # nothing armed it again
        session.arm()  # the operator's act
        assert session.state is not None and session.state.mode == DeviceMode.ARMED
    finally:
        session.close()


def _move(rig: ThreadRig, stall: bool) -> Loop:
    session = _session(rig.path)
    session.connect()
    session.arm()
    session.streaming = True
    loop = Loop(session, lambda k: 6.0 if k < 200 else -6.0 if k < 400 else 0.0)
    if stall:  # at about 0.3 m/s the device holds the rate while the host is away
        loop.skip = range(120, 160)
    try:
        loop.run(lambda: loop.k > 700)
    finally:
        session.close()
    return loop


def test_lost_steps_stay_silent_on_a_device_that_loses_none(
        rigs: Callable[..., ThreadRig]) -> None:
    loop = _move(rigs(AT_REST, hold=False), stall=True)
    assert loop.session.counters['lost_steps'] == 0
    assert not any('lost steps' in text for _, text in loop.events)
    assert abs(loop.session.steps_check.error_m) < 2.0 / 80_000
    # The host stall took the device off the stepper driver's totals; that is said, and
    # it is not lost steps.
    tracker = loop.session.tracker
    assert 1 <= tracker.rereferenced <= 2 and abs(tracker.error_steps) < 20.0
    assert sum('no step was lost' in text for _, text in loop.events) == tracker.rereferenced


def test_lost_steps_warn_on_a_device_that_loses_them(rigs: Callable[..., ThreadRig]) -> None:
    loop = _move(rigs(AT_REST, hold=False, lost_step_share=0.1), stall=False)
    assert loop.session.counters['lost_steps'] >= 1
    warnings = [text for level, text in loop.events if level == logging.WARNING]
    assert any(text.startswith('lost steps: the cart is') for text in warnings), warnings
