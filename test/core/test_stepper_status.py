"""The stepper driver's health (core.stepper.driver_status): every level, message and value.

The status is what /diagnostics says about the stepper: each branch is checked for its
level and message, and the key-value list entry by entry, with counters set to values
that differ from each other so that one read in place of another shows.
"""

from __future__ import annotations

from typing import Any

import pytest

from cip_ros.core.config import SafetyConfig, StepperConfig
from cip_ros.core.health import Health
from cip_ros.core.safety import CommandGate, CommandWatchdog, RailGuard, SinglePublisher
from cip_ros.core.stepper import CartDrive, driver_status

DT = 0.001
TOPIC = '/cip/stepper/command'


def _drive() -> CartDrive:
    stepper = StepperConfig()
    rail = RailGuard(SafetyConfig().soft_limit_m, stepper.max_acceleration_m_s2, DT)
    return CartDrive(stepper, DT, rail, lambda t: 0.0)


def _counted(drive: CartDrive, gate: CommandGate) -> None:
    """Distinct counter values: a key that reads another's counter gets a wrong number."""
    drive.rereferences, drive.braked_samples, drive.limited_samples = 3, 7, 11
    drive.driver.velocity_m_s = 0.25
    gate.refused = 5
    gate.controller_armed = True


def _values(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [k for k, _ in pairs]
    assert len(set(keys)) == len(keys)
    return dict(pairs)


def test_in_lockstep_the_watchdog_is_off_and_waits_for_the_first_command() -> None:
    drive, gate = _drive(), CommandGate(100)
    level, message, pairs = driver_status(gate, drive, None, now_ns=5_000_000, commanded=False)
    assert (level, message) == (Health.OK, 'waiting for the first command')
    assert pairs == [
        ('watchdog', 'off (lockstep)'), ('watchdog_stops', 0), ('command_age_ms', 'n/a'),
        ('command_gap_max_ms', 'n/a'), ('position_m', 0.0), ('velocity_m_s', 0.0),
        ('position_referenced', False), ('rereferences', 0), ('controller_armed', False),
        ('refused_commands', 0), ('rail_brake_samples', 0), ('limited_samples', 0),
        ('dropped_samples', 0)]


def test_every_value_comes_from_its_own_counter() -> None:
    drive, gate = _drive(), CommandGate(100)
    drive.reference(0.125)
    _counted(drive, gate)
    watchdog = CommandWatchdog(0.02, DT, 0.005)
    watchdog.fed(1_000_000)
    watchdog.fed(4_000_000)  # a gap of 3 ms
    watchdog.start(4_500_000)  # one stop
    watchdog.fed(5_000_000)  # ends it
    level, message, pairs = driver_status(gate, drive, watchdog, now_ns=14_000_000,
                                          commanded=True)
    assert (level, message) == (Health.OK, 'following commands')
    values = _values(pairs)
    assert values == {
        'watchdog': 'ok', 'watchdog_stops': 1,
        'command_age_ms': pytest.approx(9.0, abs=1e-9),
        'command_gap_max_ms': pytest.approx(3.0, abs=1e-9),
        'position_m': pytest.approx(0.125, abs=1e-15), 'velocity_m_s': 0.25,
        'position_referenced': True, 'rereferences': 3, 'controller_armed': True,
        'refused_commands': 5, 'rail_brake_samples': 7,
        'limited_samples': 11, 'dropped_samples': 0}
    # The gap is the longest since the last report: the next one starts again from 0.
    again = _values(driver_status(gate, drive, watchdog, 14_000_000, True)[2])
    assert again['command_gap_max_ms'] == 0.0


def test_a_commanded_cart_without_an_encoder_reference_is_a_warning() -> None:
    drive, gate = _drive(), CommandGate(100)
    watchdog = CommandWatchdog(0.02, DT, 0.005)
    watchdog.fed(1_000_000)
    level, message, _ = driver_status(gate, drive, watchdog, 2_000_000, commanded=True)
    assert (level, message) == (
        Health.WARN, 'following commands; position not referenced to the encoder')
    # Before the first command there is nothing to reference yet.
    level, message, _ = driver_status(gate, drive, watchdog, 2_000_000, commanded=False)
    assert (level, message) == (Health.OK, 'waiting for the first command')


@pytest.mark.parametrize('referenced', [False, True])
def test_silence_ramps_then_stops_and_says_so(referenced: bool) -> None:
    drive, gate = _drive(), CommandGate(100)
    if referenced:
        drive.reference(0.0)
    watchdog = CommandWatchdog(0.02, DT, 0.005)
    watchdog.fed(1_000_000)
    watchdog.start(30_000_000)
    level, message, pairs = driver_status(gate, drive, watchdog, 31_000_000, commanded=True)
    assert (level, message) == (Health.WARN, 'no command: ramping the cart to a stop')
    assert _values(pairs)['watchdog'] == 'ramping'
    assert _values(pairs)['watchdog_stops'] == 1
    watchdog.stopped()
    level, message, pairs = driver_status(gate, drive, watchdog, 40_000_000, commanded=True)
    assert (level, message) == (Health.WARN, 'no command: cart stopped')
    assert _values(pairs)['watchdog'] == 'stopped'
    assert _values(pairs)['command_age_ms'] == pytest.approx(39.0, abs=1e-9)


@pytest.mark.parametrize('watchdog_state', ['ok', 'ramping', 'stopped'])
def test_a_second_commander_is_an_error_whatever_the_watchdog_says(
        watchdog_state: str) -> None:
    drive, gate = _drive(), CommandGate(100)
    watch = SinglePublisher(TOPIC)
    assert watch.count(1) is None and watch.contested is None
    assert watch.count(2) == 'contested' and watch.count(3) is None
    gate.refuse(watch.contested or '')  # the node's safe state
    watchdog = CommandWatchdog(0.02, DT, 0.005)
    watchdog.fed(1_000_000)
    if watchdog_state != 'ok':
        watchdog.start(2_000_000)
    if watchdog_state == 'stopped':
        watchdog.stopped()
    level, message, pairs = driver_status(gate, drive, watchdog, 3_000_000, commanded=True)
    assert level is Health.ERROR
    assert message == f'following no command: {gate.refusing}'
    assert message.startswith('following no command: 2 publishers on /cip/stepper/command')
    assert watch.count(1) == 'cleared' and watch.contested is None
