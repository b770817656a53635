"""Core safety logic (ROS-free): rail soft limits, watchdog, stop ramp, arming, specs."""

from __future__ import annotations

import math
import random

import pytest

from cip_ros.core.config import ALL_SPECS, check_value, node_specs, SafetyConfig, StepperConfig
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.records import PlantState
from cip_ros.core.safety import (
    ArmingLimits,
    ArmingSupervisor,
    ArmState,
    braking_distance_m,
    check_not_future,
    check_sample_age,
    check_stamp_order,
    RailGuard,
    stop_time_bound_s,
    StopRamp,
    Watchdog,
)
from cip_ros.core.stepper import CartDrive, StepperDriver

SOFT_LIMIT_M = SafetyConfig().soft_limit_m
END_STOP_M = SafetyConfig().end_stop_m
DT = 0.001
STEPPER = StepperConfig()
UPRIGHT = PlantState(0.0, 0.0, 0.01, 0.0)


def _guarded_step(driver: StepperDriver, rail: RailGuard, position: float,
                  accel: float) -> tuple[float, bool]:
    """One sample as the stepper node runs it: brake when the guard says so."""
    wanted = driver.next_velocity(accel)
    braked = rail.must_brake(position, wanted)
    if braked:
        driver.stop()
    else:
        driver.command(accel)
    return position + driver.velocity_m_s * DT, braked


def test_braking_distance_and_stop_bound_closed_form() -> None:
    assert braking_distance_m(1.0, 20.0) == pytest.approx(0.025)
    assert braking_distance_m(-0.4, 20.0) == pytest.approx(0.004)
    # Timeout + v_max / a_max + margin, with the defaults: 0.02 + 0.05 + 0.1 s.
    assert stop_time_bound_s(ALL_SPECS['safety.command_timeout_s'].default,
                             STEPPER.max_velocity_m_s,
                             STEPPER.max_acceleration_m_s2) == pytest.approx(0.17)
    with pytest.raises(ConfigError, match='must be > 0'):
        braking_distance_m(1.0, 0.0)


def test_rail_defaults_leave_the_paper_runs_room() -> None:
    # The ILQR stabilisation run peaks at 0.34 m; soft limit inside the end stop.
    assert 0.34 < SOFT_LIMIT_M < END_STOP_M


def test_next_velocity_is_what_the_stepper_driver_holds() -> None:
    rng = random.Random(3)
    for _ in range(2000):
        driver = StepperDriver(STEPPER, DT)
        driver.velocity_m_s = rng.uniform(-1.0, 1.0)
        accel = rng.uniform(-60.0, 60.0)
        predicted = driver.next_velocity(accel)
        driver.command(accel)
        assert predicted == driver.velocity_m_s


def test_full_speed_run_at_the_rail_stops_inside_the_soft_limit() -> None:
    rail = RailGuard(SOFT_LIMIT_M, STEPPER.max_acceleration_m_s2, DT)
    driver = StepperDriver(STEPPER, DT)
    x, braked_at = 0.0, None
    for k in range(2000):
        x, braked = _guarded_step(driver, rail, x, 50.0)  # always asks for more
        if braked and braked_at is None:
            braked_at = (k, x)
        assert x <= SOFT_LIMIT_M
    assert driver.velocity_m_s == 0.0
    assert braked_at is not None
    # It brakes as late as it can: from 1 m/s the stop takes v^2 / (2 a) = 25 mm, so the
    # cart ends within a couple of samples' travel (1 mm each) of the limit.
    assert SOFT_LIMIT_M - 0.003 < x <= SOFT_LIMIT_M
    assert braked_at[1] == pytest.approx(SOFT_LIMIT_M - braking_distance_m(1.0, 20.0),
                                         abs=0.003)


def test_lost_steps_seen_by_the_encoder_move_the_rail_limit_with_the_cart() -> None:
    """The cart lost steps and stands 40 mm further out than the issued microsteps say.

    Judged by the steps, the drive would carry it 40 mm past the soft limit; once the
    encoder reading is taken (track), it stops inside.
    """
    lost_m = 0.04
    drive = CartDrive(STEPPER, DT, RailGuard(SOFT_LIMIT_M, STEPPER.max_acceleration_m_s2, DT),
                      lambda t: 0.0)
    drive.reference(0.0)
    true_x = lost_m  # the cart: the issued microsteps plus what it lost
    assert drive.track(0.005, tolerance_m=0.01) is None  # within the tolerance: kept
    assert drive.track(true_x, tolerance_m=0.01) == pytest.approx(lost_m)
    assert drive.rereferences == 1
    for k in range(3000):
        out, _, _ = drive.follow(50.0, k * DT)  # always asks for more
        true_x = lost_m + out.total_microsteps / STEPPER.microsteps_per_m
        assert true_x <= SOFT_LIMIT_M + 1e-9
    assert drive.driver.velocity_m_s == 0.0 and true_x > SOFT_LIMIT_M - 0.003


@pytest.mark.parametrize('seed', range(5))
def test_random_commands_never_leave_the_soft_limits(seed: int) -> None:
    rng = random.Random(seed)
    rail = RailGuard(0.2, STEPPER.max_acceleration_m_s2, DT)
    driver = StepperDriver(STEPPER, DT)
    x = 0.0
    for _ in range(20000):
        x, _ = _guarded_step(driver, rail, x, rng.choice([-40.0, -5.0, 0.0, 5.0, 40.0]))
        assert -0.2 <= x <= 0.2


def test_outside_the_limit_only_inward_motion_is_allowed() -> None:
    rail = RailGuard(0.45, 20.0, DT)
    assert rail.must_brake(0.47, 0.001)  # outward
    assert not rail.must_brake(0.47, -0.001)  # back towards the middle
    assert rail.must_brake(-0.47, -0.001)
    assert not rail.must_brake(0.47, 0.0)
    assert rail.stopping_point_m(0.1, -1.0) == pytest.approx(0.075)


def test_watchdog_expires_only_after_its_timeout() -> None:
    dog = Watchdog(0.01)
    assert not dog.expired(10**12)  # never fed: nothing to guard yet
    assert dog.age_s(0) == math.inf
    dog.feed(1_000_000_000)
    assert not dog.expired(1_010_000_000)
    assert dog.expired(1_010_000_001)
    assert dog.age_s(1_020_000_000) == pytest.approx(0.02)
    with pytest.raises(ConfigError, match='timeout = 0.0 s must be > 0'):
        Watchdog(0.0)


def test_stop_ramp_decelerates_at_the_limit_by_wall_time() -> None:
    ramp = StopRamp(DT)
    driver = StepperDriver(STEPPER, DT)
    driver.velocity_m_s = 1.0
    t0 = 5_000_000_000
    ramp.start(t0)
    assert ramp.due(t0) == 1
    driver.stop()
    # A late timer (3 ms) gets three stop samples at once: the ramp keeps a_max.
    n = ramp.due(t0 + 3_000_000)
    assert n == 3
    for _ in range(n):
        driver.stop()
    assert driver.velocity_m_s == pytest.approx(1.0 - 4 * 20.0 * DT)
    t, samples = t0 + 3_000_000, 4
    while driver.velocity_m_s > 0.0:
        t += 1_000_000
        for _ in range(ramp.due(t)):
            driver.stop()
            samples += 1
    # v_max / a_max = 50 ms, 50 samples.
    assert samples == 50
    assert (t - t0) * 1e-9 == pytest.approx(0.049)
    assert ramp.due(t + 10**9) == ramp.max_catch_up  # a long stall is capped


def test_supervisor_trips_on_a_fall_and_stays_tripped() -> None:
    sup = ArmingSupervisor(ArmingLimits())
    assert sup.state is ArmState.DISARMED and not sup.armed
    assert sup.arm(UPRIGHT, 0.0) == (True, 'armed')
    assert sup.check(PlantState(0.0, 0.0, 0.49, 0.0))
    assert not sup.check(PlantState(0.0, 0.0, -0.51, 0.0))
    assert sup.state is ArmState.TRIPPED and sup.trips == 1
    assert 'pendulum fell: |theta| = 0.510 rad > safety.fall_angle_rad = 0.5 rad' in sup.reason
    sup.disarm()  # a request does not clear a trip
    assert sup.state is ArmState.TRIPPED
    ok, why = sup.arm(PlantState(0.0, 0.0, 0.3, 0.0), 0.0)
    assert not ok and '|theta| = 0.300 rad > safety.arm_angle_rad = 0.2 rad' in why
    assert sup.arm(UPRIGHT, 0.0)[0] and sup.armed and sup.arms == 2


def test_supervisor_trips_on_nan_rail_and_stale_state() -> None:
    sup = ArmingSupervisor(ArmingLimits())
    sup.arm(UPRIGHT, 0.0)
    assert not sup.check(PlantState(0.0, 0.0, math.nan, 0.0))
    sup.arm(UPRIGHT, 0.0)
    # 0.44 m at 0.5 m/s outward: stops at 0.44 + 0.25 / 40 = 0.446 m, inside.
    assert sup.check(PlantState(0.44, 0.5, 0.0, 0.0))
    assert sup.check(PlantState(0.44, 0.6, 0.0, 0.0))  # 0.449 m
    assert not sup.check(PlantState(0.44, 0.7, 0.0, 0.0))  # 0.452 m
    assert 'beyond safety.soft_limit_m = +-0.45 m' in sup.reason
    sup.arm(UPRIGHT, 0.0)
    assert sup.check_fresh(0.199)
    assert not sup.check_fresh(0.201)
    assert 'none for 0.201 s > safety.state_timeout_s = 0.2 s' in sup.reason


def test_arming_needs_a_safe_fresh_state_and_says_why_not() -> None:
    sup = ArmingSupervisor(ArmingLimits())
    cases = [
        (None, 0.0, 'no state estimate received yet'),
        (UPRIGHT, 0.21, 'stale: the newest is 0.210 s old > safety.state_timeout_s = 0.2 s'),
        (PlantState(0.0, 0.0, 0.0, 0.6), 0.0,
         '|theta_dot| = 0.600 rad/s > safety.arm_rate_rad_s = 0.5 rad/s'),
        (PlantState(0.0, 0.06, 0.0, 0.0), 0.0,
         '|x_dot| = 0.060 m/s > safety.arm_speed_m_s = 0.05 m/s'),
        (PlantState(0.46, 0.0, 0.0, 0.0), 0.0, 'beyond safety.soft_limit_m = +-0.45 m'),
    ]
    for state, age, words in cases:
        ok, why = sup.arm(state, age)
        assert not ok and words in why, why
        assert not sup.armed
    assert sup.arm(PlantState(0.44, -0.04, -0.19, 0.49), 0.199) == (True, 'armed')
    assert sup.arm(UPRIGHT, 0.0) == (True, 'already armed')


def test_arming_limits_are_validated_with_names_and_values() -> None:
    with pytest.raises(ConfigError, match=r'safety.arm_angle_rad = 0.6 must be < '
                                          r'safety.fall_angle_rad = 0.5'):
        ArmingLimits(arm_angle_rad=0.6)
    with pytest.raises(ConfigError, match='state_timeout_s = 0.0 must be'):
        ArmingLimits(state_timeout_s=0.0)


def test_stamp_checks_name_the_stamps_and_the_limit() -> None:
    check_stamp_order(5, 5)  # a repeat (a resent sample) is not out of order
    with pytest.raises(MessageError, match='stamp 4 ns is older than the last sample 5 ns'):
        check_stamp_order(4, 5)
    now = 10**18
    check_sample_age(now - 49_000_000, now, 50_000_000)
    with pytest.raises(MessageError, match=r'0.051 s old > safety.max_input_age_s = 0.05 s'):
        check_sample_age(now - 51_000_000, now, 50_000_000)
    check_sample_age(now + 200_000_000, now, 50_000_000)  # the future is the next check's
    check_not_future(now + 5_000_000, now, 5_000_000)
    with pytest.raises(MessageError, match=r'0.005001 s ahead of the newest known time > '
                                           r'safety.max_future_s = 0.005 s'):
        check_not_future(now + 5_001_000, now, 5_000_000)


def test_safety_specs_carry_units_descriptions_and_ranges() -> None:
    safety = [s for s in ALL_SPECS.values() if s.name.startswith('safety.')]
    assert len(safety) >= 12
    for spec in safety:
        assert spec.description and spec.name and spec.nodes
        assert spec.units or isinstance(spec.default, bool), spec.name
    fall = ALL_SPECS['safety.fall_angle_rad']
    with pytest.raises(ConfigError, match=r'safety.fall_angle_rad = 0.0 must be > 0'):
        check_value(fall, 0.0)
    with pytest.raises(ConfigError, match=r'safety.command_timeout_s = 0.0 must be >= 0.001'):
        check_value(ALL_SPECS['safety.command_timeout_s'], 0.0)
    with pytest.raises(ConfigError, match="unknown node 'nonsense'"):
        node_specs('nonsense')
