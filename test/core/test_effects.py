"""Plant effects (effects.*) against closed forms and limiting cases; the fused runner.

Every effect is off by default, and then the plant, the encoders and both runners give
today's trajectory (to 1e-6, see TODAY_AT_4_S), the fused and the stepwise runner the same
floats to the last bit. Each effect is checked against physics computed here from
the parameters, not against the package's own output.
"""

from __future__ import annotations

from collections.abc import Callable
import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from cip_ros.core.config import (
    Config,
    EncoderConfig,
    from_flat,
    PhysicalParameters,
    PlantEffects,
    StepperConfig,
)
from cip_ros.core.controllers import make_controller
from cip_ros.core.estimation import make_estimator
from cip_ros.core.model import PendulumCoefficients
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import PlantState
from cip_ros.core.runner import run_closed_loop, run_stepwise, Trajectory
from cip_ros.core.scenarios import Scenario
from cip_ros.core.sensors import Encoders
from cip_ros.core.stepper import StepperDriver
from cip_ros.sim.rig import SimulatedRig

DT = 0.001
HANGING = math.pi

# Sample 4000 (t = 4 s) of the paper's stabilisation run with encoders and the Kalman filter,
# as the loop gave it before the plant effects existed: [x, x_dot, theta, theta_dot], u.
# Computed on an x86-64 with AVX-512. numpy's SIMD kernels and libm differ in the last bits
# between CPUs, and 4000 samples of feedback carry that into the angle: an AMD EPYC with
# AVX2 ends 3.1e-7 rad away. So they are compared to TODAY_ATOL, far below what a physical
# effect left on (a tip mass, a friction, a lag) moves in 4 s.
TODAY_AT_4_S = {
    'ilqr': (('-0x1.141f212d77319p-3', '-0x1.1def19ca5476ep-3', '0x1.1bc8c027f7810p-7',
              '0x1.1f6404aca14d5p-6'), '-0x1.a606efc1ac7c0p-7'),
    'smc': (('-0x1.af0d844d013aap-4', '0x1.11c304abf4d86p-4', '0x1.1d80e4da74072p-11',
             '-0x1.7ff3b10e8b8d9p-9'), '-0x1.1ee66d2497ab2p-4'),
}
TODAY_ATOL = 1e-6
ALL_EFFECTS = {'effects.tip_mass_kg': 0.05, 'effects.coulomb_friction_n_m': 0.0005,
               'effects.drive_lag_s': 0.005, 'effects.lost_steps_force_n': 12.0,
               'effects.actuation_delay_samples': 2, 'effects.cart_noise_counts': 0.5,
               'effects.pendulum_noise_counts': 0.3, 'effects.sample_jitter_s': 2e-5,
               'effects.seed': 3}


def _arrays(run: Trajectory) -> dict[str, Any]:
    return {f.name: getattr(run, f.name) for f in dataclasses.fields(run)
            if isinstance(getattr(run, f.name), np.ndarray)}


def _assert_same_run(a: Trajectory, b: Trajectory) -> None:
    first, second = _arrays(a), _arrays(b)
    assert first.keys() == second.keys()
    for name, values in first.items():
        assert values.shape == second[name].shape, name
        np.testing.assert_array_equal(values, second[name], err_msg=name)
    assert a.fell_at_s == b.fell_at_s


def _hanging_plant(params: PhysicalParameters, effects: PlantEffects, angle: float,
                   rate: float = 0.0) -> CartPendulumPlant:
    return CartPendulumPlant(params, StepperConfig(), DT,
                             PlantState(0.0, 0.0, HANGING + angle, rate), effects)


def _free_swing(plant: CartPendulumPlant, n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        out.append(plant.state)
        plant.advance(0.0, plant.total_microsteps)
    return np.array(out)


# --- all effects off -----------------------------------------------------------------------
@pytest.mark.parametrize('controller', ['ilqr', 'smc'])
def test_with_every_effect_off_the_loop_gives_todays_trajectory(stabilization: Scenario,
                                                                controller: str) -> None:
    config = from_flat({'controller_type': controller}, Config())
    assert config.effects == PlantEffects()
    for run in (run_closed_loop(config, stabilization, duration_s=4.0),
                run_stepwise(config, stabilization, duration_s=4.0)):
        state, command = TODAY_AT_4_S[controller]
        want = [float.fromhex(v) for v in (*state, command)]
        got = [*run.true_state[-1], run.command_m_s2[-1]]
        np.testing.assert_allclose(got, want, rtol=0.0, atol=TODAY_ATOL)


@pytest.mark.parametrize('sensors', ['encoders', 'ideal'])
def test_zero_noise_jitter_and_delay_give_the_effect_free_run_bit_for_bit(
        stabilization: Scenario, sensors: str) -> None:
    plain = run_closed_loop(Config(), stabilization, sensors=sensors, duration_s=3.0)
    seeded = from_flat({'effects.seed': 12345, 'effects.actuation_delay_samples': 0,
                        'effects.cart_noise_counts': 0.0, 'effects.sample_jitter_s': 0.0},
                       Config())
    _assert_same_run(plain, run_closed_loop(seeded, stabilization, sensors=sensors,
                                            duration_s=3.0))


@pytest.mark.parametrize('effects', [
    {}, *({name: value} for name, value in ALL_EFFECTS.items() if name != 'effects.seed'),
    ALL_EFFECTS, {'effects.drive_lag_s': 0.0004}, {'estimator.estimator_type': 'difference'}],
    ids=lambda e: 'all' if len(e) > 1 else next(iter(e), 'none'))
@pytest.mark.parametrize('controller', ['ilqr', 'smc'])
def test_fused_runner_equals_the_stage_objects_sample_by_sample(
        stabilization: Scenario, effects: dict[str, Any], controller: str) -> None:
    config = from_flat({**effects, 'controller_type': controller}, Config())
    _assert_same_run(run_closed_loop(config, stabilization, duration_s=2.0),
                     run_stepwise(config, stabilization, duration_s=2.0))


def test_the_simulated_rig_applies_the_same_effects_as_the_offline_runner(
        stabilization: Scenario) -> None:
    """plant_sim's rig, driven as the node graph drives it, gives the offline run's floats."""
    config = from_flat({**ALL_EFFECTS, 'controller_type': 'smc'}, Config())
    ref = run_closed_loop(config, stabilization, duration_s=2.0)
    rig = SimulatedRig(config, stabilization)
    estimator = make_estimator(config.model, config.estimator, config.encoder, config.dt_s)
    controller = make_controller('smc', config.model, config.controller, config.dt_s)
    stepper = StepperDriver(config.stepper, config.dt_s)
    truth, commands, applied = [], [], 0.0
    for _ in range(len(ref.time_s)):
        truth.append(rig.state)
        counts = rig.counts()
        assert rig.counts() == counts  # a resent sample carries the same reading
        cmd = controller.step(estimator.update(rig.encoders.to_positions(counts), applied))
        out = stepper.command(cmd.acceleration_m_s2)
        commands.append(cmd.acceleration_m_s2)
        rig.check_command(out.step_rate_hz, out.total_microsteps)
        rig.apply(out.step_rate_hz, out.total_microsteps)
        applied = out.applied_acceleration_m_s2
    np.testing.assert_array_equal(np.array(truth), ref.true_state)
    np.testing.assert_array_equal(np.array(commands), ref.command_m_s2)
    assert rig.fault is None


MOTION_EFFECTS: dict[str, float] = {'coulomb_friction_n_m': 0.001, 'drive_lag_s': 0.005,
                                    'lost_steps_force_n': 5.0, 'actuation_delay_samples': 2}


@pytest.mark.parametrize('name', [None, 'tip_mass_kg', *MOTION_EFFECTS])
def test_the_plant_is_plain_exactly_when_no_motion_effect_is_on(name: str | None) -> None:
    """A tip mass only changes the coefficients; every other effect changes the stepping."""
    values = {'tip_mass_kg': 0.05, **MOTION_EFFECTS}
    effects = PlantEffects(**({name: values[name]} if name else {}))  # type: ignore[arg-type]
    initial = PlantState(0.03, -0.2, 0.1, 0.4)
    plant = CartPendulumPlant(PhysicalParameters(), StepperConfig(), DT, initial, effects)
    assert plant.plain is (name in (None, 'tip_mass_kg'))
    assert plant.effects == effects
    assert plant.state == initial  # before the first sample, on either path
    assert CartPendulumPlant(PhysicalParameters(), StepperConfig(), DT,
                             initial).effects == PlantEffects()


# --- tip mass --------------------------------------------------------------------------------
@pytest.mark.parametrize('tip_mass', [0.02, 0.1, 0.5])
def test_tip_mass_gives_the_compound_pendulums_small_angle_period(tip_mass: float) -> None:
    p = dataclasses.replace(PhysicalParameters(), damping_n_m_s=0.0)
    plant = _hanging_plant(p, PlantEffects(tip_mass_kg=tip_mass), 0.005)
    angle = _free_swing(plant, 20000)[:, 2] - HANGING
    t = np.arange(len(angle)) * DT
    ups = np.flatnonzero((angle[:-1] < 0) & (angle[1:] >= 0))
    crossings = t[ups] - angle[ups] / (angle[ups + 1] - angle[ups]) * DT
    period = float(np.mean(np.diff(crossings)))
    # Compound pendulum: T = 2 pi sqrt(J / (g sum m_i r_i)), the nut at the tip (2 L).
    half = p.half_length_m
    pivot_inertia = p.inertia_kg_m2 + p.pendulum_mass_kg * half**2 + tip_mass * (2 * half)**2
    moment = p.pendulum_mass_kg * half + tip_mass * 2 * half
    expected = 2 * math.pi * math.sqrt(pivot_inertia / (p.gravity_m_s2 * moment))
    assert period == pytest.approx(expected, rel=2e-5)
    nominal = 2 * math.pi * math.sqrt(p.pivot_inertia_kg_m2 / (
        p.gravity_m_s2 * p.pendulum_mass_kg * half))
    assert period > nominal * (1 + 1e-3)  # mass further out: a slower pendulum


# --- pivot friction --------------------------------------------------------------------------
def test_coulomb_friction_stops_a_free_swing_when_the_coulomb_law_says() -> None:
    """Each half swing loses 2 tau_c / (m g L) of amplitude; it sticks within tau_c / (m g L).

    A linear oscillator with Coulomb friction swings in half periods of the frictionless
    one about +-delta = tau_c / (m g L) and stops at the first turning point inside the band.
    """
    p = dataclasses.replace(PhysicalParameters(), damping_n_m_s=0.0)
    mgl = p.pendulum_mass_kg * p.gravity_m_s2 * p.half_length_m
    amplitude, delta = 0.02, 0.0018
    plant = _hanging_plant(p, PlantEffects(coulomb_friction_n_m=delta * mgl), amplitude)
    states = _free_swing(plant, 6000)
    moving = np.flatnonzero(states[:, 3] != 0.0)
    stopped_at = (moving[-1] + 1) * DT
    half_swings = math.ceil((amplitude - delta) / (2 * delta))
    half_period = math.pi * math.sqrt(p.pivot_inertia_kg_m2 / mgl)
    assert stopped_at == pytest.approx(half_swings * half_period, abs=3 * DT)
    final = states[-1, 2] - HANGING
    assert abs(final) <= delta
    assert final == pytest.approx((-1) ** half_swings * (amplitude - 2 * half_swings * delta),
                                  abs=2e-5)
    assert np.all(states[moving[-1] + 1:, 2] == states[-1, 2])  # it stays stuck


def test_friction_turning_points_obey_the_energy_balance() -> None:
    """Between turning points m g L (cos a_i - cos a_i+1) = tau_c (a_i + a_i+1), any amplitude.

    Angles a_i from hanging; the work of the friction over the swing is tau_c times the
    angle swept. Turning points of the samples are refined by a parabola through three.
    """
    p = dataclasses.replace(PhysicalParameters(), damping_n_m_s=0.0)
    mgl = p.pendulum_mass_kg * p.gravity_m_s2 * p.half_length_m
    friction = 0.004
    plant = _hanging_plant(p, PlantEffects(coulomb_friction_n_m=friction), 1.2)
    angle = _free_swing(plant, 5000)[:, 2] - HANGING
    peaks = [k for k in range(1, len(angle) - 1)
             if abs(angle[k]) >= abs(angle[k - 1]) and abs(angle[k]) > abs(angle[k + 1])]
    turning = []
    for k in peaks:
        y0, y1, y2 = abs(angle[k - 1]), abs(angle[k]), abs(angle[k + 1])
        turning.append(y1 + (y0 - y2) ** 2 / (8 * (2 * y1 - y0 - y2)))
    assert len(turning) >= 4
    for a, b in zip(turning, turning[1:], strict=False):
        def balance(x: float, a: float = a) -> float:
            return mgl * (math.cos(x) - math.cos(a)) - friction * (a + x)

        assert b == pytest.approx(brentq(balance, 0.0, a), abs=2e-6)


def test_friction_holds_a_tilted_pendulum_at_rest_only_within_its_torque() -> None:
    p = PhysicalParameters()
    mgl = p.pendulum_mass_kg * p.gravity_m_s2 * p.half_length_m
    held = CartPendulumPlant(p, StepperConfig(), DT, PlantState(0.0, 0.0, 0.001, 0.0),
                             PlantEffects(coulomb_friction_n_m=1.01 * mgl * math.sin(0.001)))
    for _ in range(100):
        held.advance(0.0, 0)
    assert held.state.pendulum_angle_rad == 0.001 and held.state.pendulum_rate_rad_s == 0.0
    falls = CartPendulumPlant(p, StepperConfig(), DT, PlantState(0.0, 0.0, 0.001, 0.0),
                              PlantEffects(coulomb_friction_n_m=0.99 * mgl * math.sin(0.001)))
    for _ in range(100):
        falls.advance(0.0, 0)
    assert falls.state.pendulum_angle_rad > 0.001 and falls.state.pendulum_rate_rad_s > 0.0


# --- drive lag -------------------------------------------------------------------------------
@pytest.mark.parametrize('tau', [0.0004, 0.003, 0.02])
def test_lagged_cart_step_response_is_one_minus_exp(tau: float) -> None:
    sc, speed = StepperConfig(), 0.1  # 8 microsteps a sample
    plant = CartPendulumPlant(PhysicalParameters(), sc, DT, PlantState(0.2, 0.0, 0.0, 0.0),
                              PlantEffects(drive_lag_s=tau))
    for k in range(1, 200):
        plant.advance(speed * sc.microsteps_per_m, 8 * k)
        t = k * DT
        assert plant.state.cart_velocity_m_s == pytest.approx(
            speed * (1 - math.exp(-t / tau)), abs=1e-12)
        assert plant.state.cart_position_m == pytest.approx(
            0.2 + speed * (t - tau * (1 - math.exp(-t / tau))), abs=1e-12)
        assert plant.total_microsteps == 8 * k  # the motor is where the steps say


def test_lagged_cart_drives_the_pendulum_as_the_full_model_says() -> None:
    """The pendulum under the lagged cart's continuous acceleration (v / tau) exp(-t / tau)."""
    p, sc, tau, speed = PhysicalParameters(), StepperConfig(), 0.01, 0.1
    plant = CartPendulumPlant(p, sc, DT, PlantState(0.0, 0.0, 0.3, -0.2),
                              PlantEffects(drive_lag_s=tau))
    got = []
    for k in range(1, 101):
        plant.advance(speed * sc.microsteps_per_m, 8 * k)
        got.append(plant.state[2:])
    j = p.pivot_inertia_kg_m2
    mgl, ml, kd = (p.pendulum_mass_kg * p.gravity_m_s2 * p.half_length_m,
                   p.pendulum_mass_kg * p.half_length_m, p.damping_n_m_s)

    def rhs(t: float, y: list[float]) -> list[float]:
        accel = speed / tau * math.exp(-t / tau)
        return [y[1], (mgl * math.sin(y[0]) - ml * accel * math.cos(y[0]) - kd * y[1]) / j]

    times = np.arange(1, 101) * DT
    ref = solve_ivp(rhs, (0.0, times[-1]), [0.3, -0.2], method='DOP853', t_eval=times,
                    rtol=1e-12, atol=1e-14).y.T
    # One RK4 step per sample of a forcing that decays by e^-0.1 over it: ~1e-9 rad/s a step.
    np.testing.assert_allclose(np.array(got), ref, rtol=0.0, atol=2e-8)


@pytest.mark.parametrize(('tau', 'substeps'), [(0.0004, 3), (0.001, 1), (0.005, 1)])
def test_a_lagged_drive_integrates_the_pendulum_in_steps_no_longer_than_the_lag(
        tau: float, substeps: int) -> None:
    """ceil(dt / tau) classical RK4 steps a sample, the cart's acceleration (e / tau^2) e^(-t/tau).

    e = x_c - x_m + tau v at the start of each step (x_c' = (x_m - x_c) / tau, the motor at
    constant v); the pendulum row theta'' = g' sin - b u cos - d' theta' is integrated with u
    at the step's start, middle and end. The rate stays positive, so no friction logic enters.
    """
    p, sc, speed = PhysicalParameters(), StepperConfig(), 0.1  # 8 microsteps a sample
    c = PendulumCoefficients.from_physical(p)
    plant = CartPendulumPlant(p, sc, DT, PlantState(0.0, 0.0, 0.3, 2.0),
                              PlantEffects(drive_lag_s=tau))

    def accel(theta: float, rate: float, u: float) -> float:
        return (c.gravity_1_s2 * math.sin(theta) - c.input_1_m * u * math.cos(theta)
                - c.damping_1_s * rate)

    theta, rate, cart_m, motor_m, cart_v = 0.3, 2.0, 0.0, 0.0, 0.0
    h = DT / substeps
    for k in range(1, 51):
        plant.advance(speed * sc.microsteps_per_m, 8 * k)
        for _ in range(substeps):
            e = cart_m - motor_m + tau * speed
            u0, um, u1 = (e / tau**2 * math.exp(-t / tau) for t in (0.0, 0.5 * h, h))
            a1 = accel(theta, rate, u0)
            a2 = accel(theta + 0.5 * h * rate, rate + 0.5 * h * a1, um)
            a3 = accel(theta + 0.5 * h * (rate + 0.5 * h * a1), rate + 0.5 * h * a2, um)
            a4 = accel(theta + h * (rate + 0.5 * h * a2), rate + h * a3, u1)
            theta += h / 6.0 * (rate + 2.0 * (rate + 0.5 * h * a1)
                                + 2.0 * (rate + 0.5 * h * a2) + rate + h * a3)
            rate += h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            decay = math.exp(-h / tau)
            cart_m, cart_v = motor_m + speed * h - tau * speed + e * decay, speed - e / tau * decay
            motor_m += speed * h
        assert rate > 0.0
        assert plant.state == pytest.approx((cart_m, cart_v, theta, rate), abs=1e-12), k


# --- lost steps ------------------------------------------------------------------------------
def test_a_force_beyond_the_limit_loses_steps_at_the_limits_acceleration() -> None:
    """At rest upright, F = (m_c + m_p - (m_p L)^2 / J) a: the cart gets a = F_max / that."""
    p, sc, limit = PhysicalParameters(), StepperConfig(), 5.0
    plant = CartPendulumPlant(p, sc, DT, PlantState(0.0, 0.0, 0.0, 0.0),
                              PlantEffects(lost_steps_force_n=limit))
    effective_mass = (p.cart_mass_kg + p.pendulum_mass_kg
                      - (p.pendulum_mass_kg * p.half_length_m)**2 / p.pivot_inertia_kg_m2)
    wanted_speed = 0.05  # 50 m/s^2 in one sample: needs ~40 N
    plant.advance(wanted_speed * sc.microsteps_per_m, 50)
    speed = limit / effective_mass * DT
    assert plant.state.cart_velocity_m_s == pytest.approx(speed, rel=1e-12)
    assert plant.lost_m == pytest.approx((wanted_speed - speed) * DT, rel=1e-12)
    assert plant.state.cart_position_m == pytest.approx(50 / sc.microsteps_per_m - plant.lost_m,
                                                        abs=1e-15)
    gentle = CartPendulumPlant(p, sc, DT, PlantState(0.0, 0.0, 0.0, 0.0),
                               PlantEffects(lost_steps_force_n=limit))
    gentle.advance(0.005 * sc.microsteps_per_m, 5)  # 5 m/s^2: about 4 N, within the limit
    assert gentle.lost_m == 0.0 and gentle.state.cart_velocity_m_s == pytest.approx(0.005)


def _drive_force_terms(p: PhysicalParameters, theta: float, rate: float) -> tuple[float, float]:
    """F = A a + B on the cart, m_c a plus the force through the pivot.

    The pivot passes m (a + l theta'' cos - l theta'^2 sin), with
    theta'' = (m g l sin - m l a cos - k_d theta') / J (no pivot friction).
    """
    j, ml = p.pivot_inertia_kg_m2, p.pendulum_mass_kg * p.half_length_m
    free = (ml * p.gravity_m_s2 * math.sin(theta) - p.damping_n_m_s * rate) / j
    return (p.cart_mass_kg + p.pendulum_mass_kg - ml * ml / j * math.cos(theta) ** 2,
            ml * (math.cos(theta) * free - rate * rate * math.sin(theta)))


@pytest.mark.parametrize('tau', [0.0, 0.005])
def test_lost_steps_follow_the_force_limit_sample_by_sample(tau: float) -> None:
    """The motor runs at the issued rate unless the force on the cart would pass the limit.

    Rigid drive: the sample's acceleration is the velocity step over dt. Lagged drive: the
    cart follows x_c' = (x_m - x_c) / tau, and the limit acts on its acceleration at the
    start of the sample, (v_m - v_c) / tau. Either way the motor then runs at the fastest
    velocity the limit allows and the steps it misses are lost; the cart's travel is the
    issued steps less everything lost. Written out here from those rules.
    """
    p, sc, limit = PhysicalParameters(), StepperConfig(), 5.0
    per_step = 1.0 / sc.microsteps_per_m
    initial = PlantState(0.02, 0.1, 0.05, 0.2)
    plant = CartPendulumPlant(p, sc, DT, initial,
                              PlantEffects(drive_lag_s=tau, lost_steps_force_n=limit))
    speeds = [0.1] * 5 + [0.3] * 15 + [-0.2] * 25 + [0.0] * 15  # cruise, then beyond the limit
    exact, motor, cart, lost = 0.0, initial[0], (initial[0], initial[1]), 0.0
    previous, slipped = initial[1], set()
    for k, speed in enumerate(speeds):
        theta, rate = plant.state[2:]
        exact += speed * sc.microsteps_per_m * DT
        total = round(exact)
        plant.advance(speed * sc.microsteps_per_m, total)
        if tau == 0.0:
            wanted_v = speed
            accel = (wanted_v - previous) / DT
        else:
            wanted_v = (initial[0] + total * per_step - lost - motor) / DT
            accel = (wanted_v - cart[1]) / tau
        a_term, b_term = _drive_force_terms(p, theta, rate)
        force, v = a_term * accel + b_term, wanted_v
        if abs(force) > limit:
            allowed = (math.copysign(limit, force) - b_term) / a_term
            v = previous + allowed * DT if tau == 0.0 else cart[1] + allowed * tau
            lost += (wanted_v - v) * DT
            slipped.add(math.copysign(1.0, wanted_v - v))
        if tau == 0.0:
            cart = (initial[0] + total * per_step - lost, v)
        else:
            e0 = cart[0] - motor + tau * v
            decay = math.exp(-DT / tau)
            cart = (motor + v * DT - tau * v + e0 * decay, v - e0 / tau * decay)
            motor += v * DT
        previous = v
        if tau == 0.0 and k < 5:
            assert lost == 0.0  # a rigid drive cruising at its initial velocity needs no force
        assert plant.lost_m == pytest.approx(lost, rel=1e-9, abs=1e-15), k
        assert plant.state[:2] == pytest.approx(cart, rel=1e-9, abs=1e-12), k
        assert plant.applied_step_rate_hz == pytest.approx(v * sc.microsteps_per_m, rel=1e-9,
                                                           abs=1e-6), k
    assert slipped == {1.0, -1.0}  # steps lost both ways


# --- actuation delay -------------------------------------------------------------------------
@pytest.mark.parametrize('delay', [1, 3, 10])
def test_a_delay_of_d_samples_shifts_the_applied_motion_by_d_samples(delay: int) -> None:
    """From the upright equilibrium the pendulum waits, so the whole run shifts, bit for bit."""
    sc = StepperConfig()
    rates = [8000.0 * math.sin(0.05 * k) for k in range(120)]
    totals = [round(sum(rates[:k + 1]) * DT) for k in range(120)]
    runs = []
    for d in (0, delay):
        plant = CartPendulumPlant(PhysicalParameters(), sc, DT, PlantState(0.1, 0.0, 0.0, 0.0),
                                  PlantEffects(actuation_delay_samples=d))
        states = [plant.state]
        for rate, total in zip(rates, totals, strict=True):
            plant.advance(rate, total)
            states.append(plant.state)
            assert plant.total_microsteps == total  # what the rig checks commands against
        runs.append(np.array(states))
    plain, delayed = runs
    np.testing.assert_array_equal(delayed[delay:], plain[:len(plain) - delay])
    np.testing.assert_array_equal(delayed[:delay + 1], np.tile(plain[0], (delay + 1, 1)))


def test_a_delayed_drive_runs_at_the_initial_velocity_until_the_first_command() -> None:
    """A delay of d samples: d samples of the motor still at v0 (total 0), then the commands."""
    p, sc, d = PhysicalParameters(), StepperConfig(), 3
    initial = PlantState(0.05, 0.2, 0.02, -0.1)
    rates = [16000.0 + 8000.0 * math.sin(0.05 * k) for k in range(40)]
    totals = [round(sum(rates[:k + 1]) * DT) for k in range(40)]
    delayed = CartPendulumPlant(p, sc, DT, initial, PlantEffects(actuation_delay_samples=d))
    plain = CartPendulumPlant(p, sc, DT, initial)
    held = [(initial.cart_velocity_m_s * sc.microsteps_per_m, 0)] * d
    for k, (rate, total) in enumerate(zip(rates, totals, strict=True)):
        delayed.advance(rate, total)
        plain.advance(*(held + list(zip(rates, totals, strict=True)))[k])
        assert delayed.state == pytest.approx(plain.state, abs=1e-12), k
        assert delayed.total_microsteps == total


# --- encoder noise and jitter ----------------------------------------------------------------
def _readings(effects: PlantEffects, state: Callable[[int], PlantState],
              n: int) -> tuple[np.ndarray, np.ndarray]:
    enc = Encoders(EncoderConfig(), effects, DT)
    got, exact = [], []
    for k in range(n):
        s = state(k)
        got.append(enc.read(s))
        exact.append((s[0] * enc.cart_counts_per_m, s[2] * enc.pendulum_counts_per_rad))
    return np.array(got, dtype=float), np.array(exact)


def test_encoder_noise_adds_its_variance_to_the_quantisations() -> None:
    """Gaussian noise of std sigma, then rounding: error variance sigma^2 + 1/12 (count^2)."""
    rng = np.random.default_rng(7)
    positions = rng.uniform(-0.3, 0.3, size=(20000, 2))
    got, exact = _readings(PlantEffects(cart_noise_counts=2.0, pendulum_noise_counts=0.7),
                           lambda k: PlantState(positions[k, 0], 0.0, positions[k, 1], 0.0),
                           len(positions))
    error = got - exact
    assert np.std(error[:, 0]) == pytest.approx(math.sqrt(4.0 + 1 / 12), rel=0.03)
    assert np.std(error[:, 1]) == pytest.approx(math.sqrt(0.49 + 1 / 12), rel=0.03)
    assert abs(np.mean(error[:, 0])) < 0.05


def test_sample_jitter_reads_the_state_at_a_shifted_instant() -> None:
    """A cart at 1 m/s read with jitter std sigma: position error std v sigma (plus rounding)."""
    sigma = 1e-4
    got, exact = _readings(PlantEffects(sample_jitter_s=sigma),
                           lambda k: PlantState(0.001 * k, 1.0, 0.0, 0.0), 20000)
    error_counts = got[:, 0] - exact[:, 0]
    expected = math.sqrt((1.0 * sigma * 80000.0)**2 + 1 / 12)
    assert np.std(error_counts) == pytest.approx(expected, rel=0.03)
    assert np.max(np.abs(error_counts)) <= 0.5 * DT * 80000.0 + 0.5  # clipped to dt / 2


def test_noise_is_reproducible_by_seed_and_independent_of_other_effects() -> None:
    def state(k: int) -> PlantState:
        return PlantState(0.01 * math.sin(k), 0.0, 0.02 * math.cos(k), 0.0)

    base = PlantEffects(cart_noise_counts=1.0, seed=4)
    first, _ = _readings(base, state, 500)
    again, _ = _readings(base, state, 500)
    other, _ = _readings(dataclasses.replace(base, seed=5), state, 500)
    with_jitter, _ = _readings(dataclasses.replace(base, sample_jitter_s=1e-5), state, 500)
    np.testing.assert_array_equal(first, again)
    assert np.any(first != other)
    np.testing.assert_array_equal(first, with_jitter)  # still velocities are 0: no shift


@pytest.mark.parametrize('cfg', [EncoderConfig(), EncoderConfig(cart_zero_counts=7.0)])
def test_encoders_read_plainly_unless_noise_or_jitter_is_on(cfg: EncoderConfig) -> None:
    assert Encoders(cfg).plain is True
    assert Encoders(cfg, PlantEffects(seed=5)).plain is True
    for effect in ({'cart_noise_counts': 0.1}, {'pendulum_noise_counts': 0.1},
                   {'sample_jitter_s': 1e-5}):
        assert Encoders(cfg, PlantEffects(**effect)).plain is False  # type: ignore[arg-type]


def test_noisy_readings_follow_the_documented_draws() -> None:
    """Reading k uses row k of PCG64(seed)'s standard normals: (jitter, cart, pendulum).

    counts = round((x + x_dot delta) counts/m + n_cart sigma_cart), delta = n_jitter sigma_t
    clipped to half a sample; the same for the pendulum. 5000 readings cross the block of
    draws the encoders make at once.
    """
    sigma_x, sigma_theta, sigma_t, seed = 0.8, 0.6, 4e-4, 11
    effects = PlantEffects(cart_noise_counts=sigma_x, pendulum_noise_counts=sigma_theta,
                           sample_jitter_s=sigma_t, seed=seed)
    cfg = EncoderConfig()
    enc = Encoders(cfg, effects, DT)
    per_m, per_rad = cfg.cart_counts_per_m, cfg.pendulum_counts_per_rev / (2.0 * math.pi)
    normals = np.random.Generator(np.random.PCG64(seed)).standard_normal((5000, 3))
    for k, (n_t, n_x, n_theta) in enumerate(normals.tolist()):
        s = PlantState(0.01 * math.sin(k), 0.3 * math.cos(k), 0.2 * math.sin(0.7 * k),
                       -1.1 * math.cos(0.3 * k))
        delta = min(max(n_t * sigma_t, -0.5 * DT), 0.5 * DT)
        x, theta = s[0] + s[1] * delta, s[2] + s[3] * delta
        assert enc.read(s) == (math.floor(x * per_m + n_x * sigma_x + 0.5),
                               math.floor(theta * per_rad + n_theta * sigma_theta + 0.5)), k


def test_sampling_jitter_is_clipped_to_half_the_default_sample() -> None:
    """A cart at 1 m/s through x = 0: a shift of delta reads delta * 80000 counts, at most 40."""
    enc = Encoders(EncoderConfig(), PlantEffects(sample_jitter_s=0.001))  # std of one sample
    counts = [enc.read(PlantState(0.0, 1.0, 0.0, 0.0)).cart_counts for _ in range(2000)]
    assert max(counts) == 40 and min(counts) == -40  # |N| > 0.5 for most draws: clipped


def test_bad_effect_values_are_refused_with_the_limit() -> None:
    with pytest.raises(Exception, match='effects.drive_lag_s = -0.1 must be >= 0'):
        from_flat({'effects.drive_lag_s': -0.1}, Config())
    with pytest.raises(Exception, match='effects.actuation_delay_samples = 1.5 must be a whole'):
        from_flat({'effects.actuation_delay_samples': 1.5}, Config())


def test_a_brief_pull_moves_a_sticking_pendulum_and_friction_catches_it_again() -> None:
    """A lagged velocity step pulls hard for ~tau; friction then stops the swing it started."""
    p, sc = PhysicalParameters(), StepperConfig()
    plant = CartPendulumPlant(p, sc, DT, PlantState(0.0, 0.0, 0.0, 0.0),
                              PlantEffects(coulomb_friction_n_m=0.05, drive_lag_s=0.0005))
    plant.advance(0.01 * sc.microsteps_per_m, 1)  # 0.01 m/s: 20 m/s^2 at first, then ~0
    for _ in range(200):
        plant.advance(0.0, 1)
    theta, rate = plant.state[2:]
    assert rate == 0.0
    # Pushed back by the cart's forward acceleration, at most as far as the whole kick
    # (m_p L / J) dv decelerated by the friction tau_c / J goes: kick^2 / (2 tau_c / J).
    kick = p.pendulum_mass_kg * p.half_length_m / p.pivot_inertia_kg_m2 * 0.01
    assert -kick**2 / (2 * 0.05 / p.pivot_inertia_kg_m2) < theta < 0.0
