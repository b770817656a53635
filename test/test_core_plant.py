"""Plant, encoders, stepper and disturbance against closed-form physics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cip_ros.core.config import EncoderConfig, PhysicalParameters, StepperConfig
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.model import pendulum_energy_j
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import PlantState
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


def test_matched_disturbance_is_added_before_the_limits() -> None:
    drv = StepperDriver(StepperConfig(), DT)
    out = drv.command(1.0, 0.08)
    assert out.applied_acceleration_m_s2 == pytest.approx(1.08)
