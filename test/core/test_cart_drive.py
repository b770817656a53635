"""The stepper node's cart drive (core.stepper.CartDrive), against its documented rules.

Each sample adds d_m(t) to the command (eq. 7) and issues whole microsteps; the cart's
position is the issued steps until the encoder references it, and again whenever the two
part by more than the tolerance; RailGuard brakes a sample that would overrun the soft
limit; the drive counts the samples a brake or a limit acted on.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest

from cip_ros.core.config import StepperConfig
from cip_ros.core.safety import RailGuard
from cip_ros.core.stepper import CartDrive

DT = 0.001


def _drive(soft_limit_m: float, disturbance: Callable[[float], float]) -> CartDrive:
    cfg = StepperConfig()
    return CartDrive(cfg, DT, RailGuard(soft_limit_m, cfg.max_acceleration_m_s2, DT),
                     disturbance)


def test_cart_drive_applies_the_command_plus_the_disturbance_of_the_sample() -> None:
    """d_m(t) of each sample time is added (eq. 7); the cart moves by whole microsteps."""
    mpm = StepperConfig().microsteps_per_m

    def d(t: float) -> float:
        return 0.5 if t >= 0.005 else 0.0

    drive = _drive(0.45, d)
    assert (drive.position_m, drive.referenced) == (0.0, False)
    velocity = exact = 0.0
    for k in range(10):
        out, dm, braked = drive.follow(1.0, k * DT)
        assert dm == d(k * DT) and braked is False
        assert out.applied_acceleration_m_s2 == pytest.approx(1.0 + dm, abs=1e-9)
        velocity += (1.0 + dm) * DT
        exact += velocity * mpm * DT
        assert drive.driver.velocity_m_s == pytest.approx(velocity, rel=1e-12)
        assert abs(out.total_microsteps - exact) <= 0.5 + 1e-9
        assert drive.position_m == pytest.approx(out.total_microsteps / mpm, rel=1e-15)
    assert (drive.braked_samples, drive.limited_samples) == (0, 0)


def test_cart_drive_position_is_referenced_once_to_the_encoder() -> None:
    mpm = StepperConfig().microsteps_per_m
    drive = _drive(0.45, lambda t: 0.0)
    for k in range(30):
        drive.follow(2.0, k * DT)
    before = drive.driver.total_microsteps
    assert before > 0
    drive.reference(0.1234)
    assert drive.referenced is True
    assert drive.position_m == pytest.approx(0.1234, abs=1e-15)
    for k in range(30, 60):
        drive.follow(2.0, k * DT)
    moved = drive.driver.total_microsteps - before
    assert drive.position_m == pytest.approx(0.1234 + moved / mpm, abs=1e-15)


def test_cart_drive_takes_the_encoder_again_only_beyond_the_tolerance() -> None:
    """track() returns encoder - issued and re-references when |it| > tolerance, else None."""
    at_home = _drive(0.45, lambda t: 0.0)
    assert at_home.track(0.01, 0.01) is None  # exactly at the tolerance: kept
    assert (at_home.position_m, at_home.rereferences) == (0.0, 0)
    drive = _drive(0.45, lambda t: 0.0)
    for k in range(30):
        drive.follow(2.0, k * DT)
    issued = drive.position_m
    assert issued > 0.0
    assert drive.track(issued + 0.004, 0.005) is None
    assert drive.position_m == issued and drive.rereferences == 0
    assert drive.track(issued - 0.03, 0.005) == pytest.approx(-0.03, abs=1e-15)
    assert drive.position_m == pytest.approx(issued - 0.03, abs=1e-15) and drive.referenced
    assert drive.track(issued + 0.02, 0.005) == pytest.approx(0.05, abs=1e-15)
    assert drive.rereferences == 2


@pytest.mark.parametrize(('command', 'disturbance'), [(20.0, 0.0), (0.0, 20.0)])
def test_cart_drive_brakes_when_the_next_sample_would_overrun_the_soft_limit(
        command: float, disturbance: float) -> None:
    """RailGuard's rule on command + d_m: x + v' dt + v'^2 / (2 a) > soft limit brakes.

    v' is the velocity the sample would hold (+a dt, up to v_max); a brake ramps down by
    a dt. The disturbance counts like the command: the cart does not tell them apart.
    """
    cfg, limit = StepperConfig(), 0.02
    a, v_max = cfg.max_acceleration_m_s2, cfg.max_velocity_m_s
    drive = _drive(limit, lambda t: disturbance)
    braked_count = 0
    for k in range(300):
        x, v = drive.position_m, drive.driver.velocity_m_s
        v_next = min(v + a * DT, v_max)
        expected = x + v_next * DT + v_next**2 / (2.0 * a) > limit
        out, dm, braked = drive.follow(command, k * DT)
        assert braked is expected and dm == disturbance
        if braked:
            braked_count += 1
            assert drive.driver.velocity_m_s == pytest.approx(max(v - a * DT, 0.0), abs=1e-12)
            assert not out.acceleration_limited and not out.rate_limited
        assert drive.position_m <= limit
    assert braked_count > 0 and drive.braked_samples == braked_count
    assert drive.limited_samples == 0


def test_cart_drive_counts_the_samples_a_limit_acted_on() -> None:
    drive = _drive(0.45, lambda t: 0.0)
    for k in range(5):
        out, _, _ = drive.follow(30.0, k * DT)  # over a_max = 20 m/s^2
        assert out.acceleration_limited and not out.rate_limited
    for k in range(5, 10):
        drive.follow(-5.0, k * DT)
    assert drive.limited_samples == 5 and drive.braked_samples == 0
