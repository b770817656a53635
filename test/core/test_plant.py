"""Plant, encoders, stepper and disturbance against closed-form physics."""

from __future__ import annotations

from collections.abc import Callable
import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cip_ros.core.config import EncoderConfig, PhysicalParameters, StepperConfig
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.model import pendulum_energy_j
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import EncoderCounts, PlantState
from cip_ros.core.sensors import Encoders
from cip_ros.core.stepper import StepperDriver

DT = 0.001


def _free_run(plant: CartPendulumPlant, n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        out.append(plant.state)
        plant.advance(0.0, plant.total_microsteps)
    return np.array(out)


def test_small_angle_period_about_hanging_position() -> None:
    p = dataclasses.replace(PhysicalParameters(), damping_n_m_s=0.0)
    plant = CartPendulumPlant(p, StepperConfig(), DT, PlantState(0.0, 0.0, math.pi + 0.01, 0.0))
    theta = _free_run(plant, 20000)[:, 2] - math.pi
    t = np.arange(len(theta)) * DT
    ups = np.flatnonzero((theta[:-1] < 0) & (theta[1:] >= 0))
    # Linear interpolation of the upward zero crossings.
    crossings = t[ups] - theta[ups] / (theta[ups + 1] - theta[ups]) * DT
    period = float(np.mean(np.diff(crossings)))
    j = p.inertia_kg_m2 + p.pendulum_mass_kg * p.half_length_m**2
    expected = 2 * math.pi * math.sqrt(j / (p.pendulum_mass_kg * p.gravity_m_s2 * p.half_length_m))
    assert period == pytest.approx(expected, rel=1e-5)


def test_energy_is_conserved_without_damping_or_input() -> None:
    p = dataclasses.replace(PhysicalParameters(), damping_n_m_s=0.0)
    plant = CartPendulumPlant(p, StepperConfig(), DT, PlantState(0.0, 0.0, 2.5, 1.0))
    states = _free_run(plant, 10000)
    energy = np.array([pendulum_energy_j(s, p) for s in states])
    assert np.max(np.abs(energy - energy[0])) < 1e-9 * abs(energy[0]) + 1e-12


def test_damping_removes_energy() -> None:
    p = PhysicalParameters()
    plant = CartPendulumPlant(p, StepperConfig(), DT, PlantState(0.0, 0.0, 2.5, 1.0))
    states = _free_run(plant, 5000)
    energy = [pendulum_energy_j(s, p) for s in states]
    assert energy[-1] < energy[0]


def test_cart_moves_by_the_steps_issued_and_kicks_the_pendulum() -> None:
    p, sc = PhysicalParameters(), StepperConfig()
    plant = CartPendulumPlant(p, sc, DT, PlantState(0.036, 0.0, 0.0, 0.0))
    plant.advance(8000.0, 8)  # 0.1 m/s, 8 microsteps in the first sample
    s = plant.state
    assert s.cart_position_m == pytest.approx(0.036 + 8 / sc.microsteps_per_m, abs=1e-15)
    assert s.cart_velocity_m_s == pytest.approx(0.1)
    # An impulse dv at theta = 0 changes theta_dot by -(m_p L / J) dv; gravity adds
    # O(theta dt) afterwards, which is zero here to first order.
    j = p.inertia_kg_m2 + p.pendulum_mass_kg * p.half_length_m**2
    assert s.pendulum_rate_rad_s == pytest.approx(-p.pendulum_mass_kg * p.half_length_m / j * 0.1,
                                                  rel=1e-4)
    with pytest.raises(MessageError, match='not finite'):
        plant.advance(math.inf, 0)


def _imposed_cart_reference(p: PhysicalParameters, theta0: float, rate0: float,
                            velocities: list[float], dt: float,
                            ramp_s: float = 1e-7) -> np.ndarray:
    """(theta, theta_dot) at each sample boundary, from scipy's solve_ivp of the full model.

    J theta'' = m_p g L sin(theta) - m_p L a(t) cos(theta) - k_d theta', with the cart's
    motion imposed: its velocity changes to ``velocities[k]`` at the start of sample k by
    a constant acceleration over ``ramp_s`` (the limit of a short ramp is the stepper's
    velocity step), then it coasts at that velocity for the rest of the sample.
    """
    j = p.inertia_kg_m2 + p.pendulum_mass_kg * p.half_length_m**2
    mgl, ml, kd = (p.pendulum_mass_kg * p.gravity_m_s2 * p.half_length_m,
                   p.pendulum_mass_kg * p.half_length_m, p.damping_n_m_s)

    def rhs(accel: float) -> Callable[[float, list[float]], list[float]]:
        return lambda t, y: [y[1], (mgl * math.sin(y[0]) - ml * accel * math.cos(y[0])
                                    - kd * y[1]) / j]

    y, v, out = [theta0, rate0], 0.0, []
    for k, target in enumerate(velocities):
        t0 = k * dt
        for a, lo, hi in (((target - v) / ramp_s, t0, t0 + ramp_s), (0.0, t0 + ramp_s, t0 + dt)):
            y = solve_ivp(rhs(a), (lo, hi), y, method='DOP853', rtol=1e-12,
                          atol=1e-14).y[:, -1].tolist()
        v = target
        out.append(y)
    return np.array(out)


@pytest.mark.parametrize('theta0', [0.3, 0.55, 0.8])
def test_stepper_driven_plant_away_from_upright_matches_the_full_model(theta0: float) -> None:
    """The cart-to-pendulum kick scales with cos(theta).

    Checked where cos(theta) is far from 1, through changes of the step rate of both signs.
    """
    p, sc = PhysicalParameters(), StepperConfig()
    velocities = [0.2, 0.2, 0.5, -0.1, -0.4, 0.0, 0.3, 0.3, -0.05, 0.0] * 3
    plant = CartPendulumPlant(p, sc, DT, PlantState(0.01, 0.0, theta0, -0.4))
    got, total, exact = [], 0, 0.0
    for v in velocities:
        exact += v * sc.microsteps_per_m * DT
        total = round(exact)
        plant.advance(v * sc.microsteps_per_m, total)
        got.append((plant.state.pendulum_angle_rad, plant.state.pendulum_rate_rad_s))
        assert plant.state.cart_position_m == pytest.approx(0.01 + total / sc.microsteps_per_m,
                                                            abs=1e-15)
        assert plant.state.cart_velocity_m_s == pytest.approx(v, abs=1e-15)
    expected = _imposed_cart_reference(p, theta0, -0.4, velocities, DT)
    # The ramp of 1e-7 s stands in for the impulse; it moves theta_dot by O(1e-7).
    np.testing.assert_allclose(np.array(got), expected, rtol=0.0, atol=2e-7)


def test_plant_rejects_bad_setup() -> None:
    with pytest.raises(ConfigError, match='dt'):
        CartPendulumPlant(PhysicalParameters(), StepperConfig(), 0.0, PlantState(0, 0, 0, 0))
    with pytest.raises(ConfigError, match='not finite'):
        CartPendulumPlant(PhysicalParameters(), StepperConfig(), DT,
                          PlantState(0, 0, math.nan, 0))


def test_encoder_quantisation() -> None:
    enc = Encoders(EncoderConfig())
    rng = np.random.default_rng(1)
    for x, th in rng.uniform(-0.5, 0.5, size=(200, 2)):
        counts = enc.read(PlantState(x, 0.0, th, 0.0))
        assert isinstance(counts.cart_counts, int)
        pos = enc.to_positions(counts)
        assert abs(pos.cart_position_m - x) <= 0.5 / 80000 + 1e-15
        assert abs(pos.pendulum_angle_rad - th) <= 0.5 * 2 * math.pi / 1024 + 1e-15
    assert enc.read(PlantState(1.0, 0.0, 2 * math.pi, 0.0)) == (80000, 1024)
    assert enc.read(PlantState(0.4 / 80000, 0.0, 0.0, 0.0)).cart_counts == 0
    assert enc.read(PlantState(0.6 / 80000, 0.0, 0.0, 0.0)).cart_counts == 1


@pytest.mark.parametrize(('counts', 'shown'), [
    ((math.nan, 0), r'\(nan, 0\)'), ((0, math.nan), r'\(0, nan\)'), ((0, math.inf), r'\(0, inf\)'),
])
def test_non_finite_counts_are_rejected_and_named(counts: tuple[float, float],
                                                  shown: str) -> None:
    enc = Encoders(EncoderConfig())
    with pytest.raises(MessageError, match=f'encoder counts {shown} are not finite'):
        enc.to_positions(EncoderCounts(*counts))  # type: ignore[arg-type]


def _calibrated(cart: int, pendulum: int, cfg: EncoderConfig) -> tuple[float, float]:
    """EncoderConfig's formula, the angle wrapped with a modulo into [-pi, pi)."""
    x = cfg.cart_sign * (cart - cfg.cart_zero_counts) / cfg.cart_counts_per_m
    theta = cfg.pendulum_sign * (pendulum - cfg.pendulum_upright_counts) * 2.0 * math.pi \
        / cfg.pendulum_counts_per_rev
    return x, (theta + math.pi) % (2.0 * math.pi) - math.pi


@pytest.mark.parametrize('cfg', [
    EncoderConfig(cart_zero_counts=1234.0, cart_sign=-1.0, pendulum_upright_counts=512.0,
                  pendulum_sign=-1.0),
    EncoderConfig(cart_zero_counts=-40000.0, pendulum_upright_counts=-300.0),
    EncoderConfig(pendulum_counts_per_rev=4096.0, pendulum_upright_counts=2048.0),
])
def test_calibrated_positions_follow_the_documented_formula(cfg: EncoderConfig) -> None:
    enc = Encoders(cfg)
    rng = np.random.default_rng(3)
    half_rev = cfg.pendulum_counts_per_rev / 2
    for cart, pendulum in rng.integers(-200000, 200000, size=(300, 2)):
        if (pendulum - cfg.pendulum_upright_counts) % half_rev == 0:
            continue  # exactly half a revolution: the ends of the interval, checked apart
        got = enc.to_positions(EncoderCounts(int(cart), int(pendulum)))
        x, theta = _calibrated(int(cart), int(pendulum), cfg)
        assert got.cart_position_m == pytest.approx(x, rel=1e-12, abs=1e-15)
        assert got.pendulum_angle_rad == pytest.approx(theta, rel=1e-9, abs=1e-9)
        assert -math.pi <= got.pendulum_angle_rad <= math.pi



def test_stepper_limits_are_enforced_and_reported() -> None:
    cfg = StepperConfig(max_velocity_m_s=0.5, max_acceleration_m_s2=10.0)
    drv = StepperDriver(cfg, DT)
    out = drv.command(25.0)
    assert out.acceleration_limited and not out.rate_limited
    assert out.applied_acceleration_m_s2 == pytest.approx(10.0)
    for _ in range(100):
        out = drv.command(10.0)
    assert out.rate_limited
    assert drv.velocity_m_s == 0.5
    assert out.step_rate_hz == pytest.approx(0.5 * cfg.microsteps_per_m)
    assert out.applied_acceleration_m_s2 == pytest.approx(0.0)
    with pytest.raises(MessageError):
        drv.command(math.nan)


def test_stepper_issues_whole_microsteps_without_drift() -> None:
    cfg = StepperConfig()
    drv = StepperDriver(cfg, DT)
    exact = 0.0
    for k in range(3000):
        out = drv.command(3.0 * math.sin(0.01 * k))
        exact += out.step_rate_hz * DT
        assert isinstance(out.total_microsteps, int)
        assert abs(out.total_microsteps - exact) <= 0.5 + 1e-9


def test_stepper_stop_ramps_at_the_acceleration_limit() -> None:
    cfg = StepperConfig(max_acceleration_m_s2=10.0)
    drv = StepperDriver(cfg, DT)
    for _ in range(50):
        drv.command(10.0)
    assert drv.velocity_m_s == pytest.approx(0.5)
    n = 0
    while drv.velocity_m_s != 0.0:
        out = drv.stop()
        assert abs(out.applied_acceleration_m_s2) <= 10.0 + 1e-9
        n += 1
    assert n == 50


def test_a_new_stepper_driver_has_issued_nothing_and_keeps_its_limits() -> None:
    cfg = StepperConfig(max_velocity_m_s=0.7, max_acceleration_m_s2=12.0)
    drv = StepperDriver(cfg, DT)
    assert drv.total_microsteps == 0 and drv.velocity_m_s == 0.0
    assert drv.config is cfg  # the driver node reports its limits from here
    with pytest.raises(ConfigError, match=r'sample time dt = 0\.0 s must be > 0'):
        StepperDriver(cfg, 0.0)


def test_without_a_disturbance_the_command_is_applied_as_given() -> None:
    drv = StepperDriver(StepperConfig(), DT)
    out = drv.command(1.5)
    assert out.applied_acceleration_m_s2 == pytest.approx(1.5, abs=1e-9)
    assert drv.velocity_m_s == pytest.approx(1.5 * DT, rel=1e-12)
    assert not out.acceleration_limited and not out.rate_limited
    with pytest.raises(MessageError, match=r'commanded acceleration nan m/s\^2 is not finite'):
        drv.command(math.nan)


def test_the_velocity_limit_holds_backwards_too() -> None:
    cfg = StepperConfig(max_velocity_m_s=0.5, max_acceleration_m_s2=10.0)
    drv = StepperDriver(cfg, DT)
    for _ in range(49):
        out = drv.command(-10.0)
        assert not out.rate_limited
    assert drv.velocity_m_s == pytest.approx(-0.49, abs=1e-12)
    drv.command(-10.0)  # at -v_max, to rounding
    out = drv.command(-10.0)
    assert out.rate_limited and not out.acceleration_limited
    assert drv.velocity_m_s == -0.5
    assert out.step_rate_hz == pytest.approx(-0.5 * cfg.microsteps_per_m)
    assert out.applied_acceleration_m_s2 == pytest.approx(0.0, abs=1e-9)


def test_a_stop_ramp_reports_no_limit_acting() -> None:
    drv = StepperDriver(StepperConfig(), DT)
    for _ in range(10):
        drv.command(20.0)
    out = drv.stop()
    assert out.applied_acceleration_m_s2 == pytest.approx(-20.0, abs=1e-9)
    assert out.acceleration_limited is False and out.rate_limited is False



def test_matched_disturbance_is_added_before_the_limits() -> None:
    drv = StepperDriver(StepperConfig(), DT)
    out = drv.command(1.0, 0.08)
    assert out.applied_acceleration_m_s2 == pytest.approx(1.08)


@pytest.mark.parametrize(('command', 'disturbance', 'applied', 'limited'), [
    (19.95, 0.08, 20.0, True),      # the sum is clipped, not the command alone
    (-19.95, -0.08, -20.0, True),
    (25.0, -0.08, 20.0, True),      # clip-then-add would apply 19.92
    (-25.0, 0.08, -20.0, True),
    (19.95, 0.05, 20.0, False),     # exactly at the limit: nothing clipped
    (20.03, -0.08, 19.95, False),   # over the limit alone, within it with d_m
])
def test_disturbance_and_the_acceleration_limit(command: float, disturbance: float,
                                                applied: float, limited: bool) -> None:
    drv = StepperDriver(StepperConfig(), DT)
    out = drv.command(command, disturbance)
    assert out.applied_acceleration_m_s2 == pytest.approx(applied, abs=1e-9)
    assert out.acceleration_limited is limited
    assert not out.rate_limited


def test_disturbance_at_the_velocity_limit() -> None:
    cfg = StepperConfig(max_velocity_m_s=0.5)
    drv = StepperDriver(cfg, DT)
    for _ in range(25):
        drv.command(20.0)
    assert drv.velocity_m_s == pytest.approx(0.5)
    out = drv.command(-0.5, 0.6)   # the sum (+0.1) would push past v_max: held at v_max
    assert out.rate_limited and out.applied_acceleration_m_s2 == pytest.approx(0.0, abs=1e-9)
    out = drv.command(0.5, -0.6)   # the sum (-0.1) brakes: followed
    assert not out.rate_limited
    assert out.applied_acceleration_m_s2 == pytest.approx(-0.1, abs=1e-9)


def test_a_push_changes_the_rate_at_once_and_rejects_non_finite_values() -> None:
    plant = CartPendulumPlant(PhysicalParameters(), StepperConfig(), DT,
                              PlantState(0.0, 0.0, 0.1, 0.2))
    plant.push(1.5)
    assert plant.state.pendulum_angle_rad == 0.1
    assert plant.state.pendulum_rate_rad_s == pytest.approx(1.7, abs=1e-15)
    with pytest.raises(MessageError, match='not finite'):
        plant.push(math.nan)
    assert plant.state.pendulum_rate_rad_s == pytest.approx(1.7, abs=1e-15)
