"""Behaviour of the core that the closed-loop and design tests leave open.

Found by the mutation test (./scripts/mutation-test, docs/mutation.md): each test pins a
documented behaviour against an independent value (a closed form, the documented formula
written out here, or the second implementation in test/reference_loop.py).
"""

from __future__ import annotations

from collections.abc import Callable
import dataclasses
import json
import logging
import math

import numpy as np
import pytest
import reference_loop as ref
from scipy.linalg import solve_continuous_are

from cip_ros.core.config import (
    ControllerConfig,
    EncoderConfig,
    EstimatorConfig,
    PhysicalParameters,
    PlantEffects,
    StepperConfig,
)
from cip_ros.core.controllers import IntegralLqr, IntegralSlidingMode, transferred
from cip_ros.core.design import (
    _check_stabilizable,
    design_ilqr,
    design_sliding_surface,
    is_stable,
    stability_bound,
    STABILITY_MARGIN,
)
from cip_ros.core.errors import ConfigError, DesignError, MessageError
from cip_ros.core.estimation import (
    design_kalman,
    DifferenceEstimator,
    KalmanEstimator,
    make_estimator,
)
from cip_ros.core.metrics import compute_metrics, Metrics, settling_time
from cip_ros.core.model import PendulumCoefficients
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import EncoderCounts, JointPositions, PlantState
from cip_ros.core.safety import RailGuard
from cip_ros.core.sensors import Encoders
from cip_ros.core.stepper import CartDrive, StepperDriver

DT = 0.001
CONTROLLERS = [IntegralLqr, IntegralSlidingMode]


def _rig(p: PhysicalParameters) -> ref.Rig:
    return ref.Rig(p.gravity_m_s2, p.pendulum_mass_kg, p.half_length_m, p.inertia_kg_m2,
                   p.damping_n_m_s)


# Controllers


@pytest.mark.parametrize('controller', CONTROLLERS)
@pytest.mark.parametrize('index', range(4))
@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_a_non_finite_entry_anywhere_in_the_state_is_rejected(
        controller: type[IntegralLqr | IntegralSlidingMode], index: int, bad: float) -> None:
    ctrl = controller(PhysicalParameters(), ControllerConfig(), DT)
    state = [0.01, -0.02, 0.03, -0.04]
    state[index] = bad
    with pytest.raises(MessageError, match='state estimate .* is not finite'):
        ctrl.step(PlantState(*state))
    assert ctrl.integral_m_s == 0.0


@pytest.mark.parametrize('controller', CONTROLLERS)
def test_a_zero_sample_time_is_rejected_by_both_controllers(
        controller: type[IntegralLqr | IntegralSlidingMode]) -> None:
    with pytest.raises(ConfigError, match=r'sample time dt = 0\.0 s must be > 0'):
        controller(PhysicalParameters(), ControllerConfig(), 0.0)


def test_commands_carry_the_integral_state_and_the_sliding_variable() -> None:
    """After n samples at a constant state the integral is n x dt (eq. 2).

    The SMC's sliding variable is S = c x_g (eq. 8) with c from the reference design; the
    ILQR has none and reports NaN.
    """
    p, tuning = PhysicalParameters(), ControllerConfig()
    rig = _rig(p)
    c = ref.sliding_surface(rig, ref.lqr_gain(rig, tuning.q_diag, tuning.r))
    state = PlantState(0.02, -0.1, 0.05, 0.3)
    ilqr, smc = IntegralLqr(p, tuning, DT), IntegralSlidingMode(p, tuning, DT)
    for n in range(1, 6):
        cmd_l, cmd_s = ilqr.step(state), smc.step(state)
        integral = n * state.cart_position_m * DT
        assert cmd_l.integral_state_m_s == pytest.approx(integral, rel=1e-12)
        assert cmd_s.integral_state_m_s == pytest.approx(integral, rel=1e-12)
        assert math.isnan(cmd_l.sliding_variable)
        assert cmd_s.sliding_variable == pytest.approx(float(c @ [*state, integral]),
                                                       rel=1e-9)


@pytest.mark.parametrize(('k_sw', 'alpha'), [(2.5, 0.5), (0.2, 0.9)])
def test_bumpless_alignment_with_other_reaching_laws(k_sw: float, alpha: float) -> None:
    """After align_integral the law gives the target command, for any k_sw and alpha."""
    tuning = dataclasses.replace(ControllerConfig(), k_sw=k_sw, alpha=alpha)
    smc = IntegralSlidingMode(PhysicalParameters(), tuning, DT)
    state = PlantState(-0.1, 0.2, -0.03, 0.5)
    for target in (-3.0, 0.0, 2.5):
        smc.align_integral(state, target)
        assert smc.output(state, smc.integral_m_s) == pytest.approx(target, abs=1e-9)


@pytest.mark.parametrize('kind', ['ilqr', 'smc'])
def test_a_transferred_controller_takes_over_at_the_last_command(kind: str) -> None:
    """The integral state solves eq. (21) or eq. (17) for the last command at the state.

    Expected integral from the reference gains: ILQR (-u - k_1..4 x) / k_5; SMC
    S = sgn(r) (|r| / k_sw)^(1 / alpha) with r = -u c b_g - c A_g x, then (S - c_1..4 x) / c_5.
    """
    p, tuning = PhysicalParameters(), ControllerConfig()
    rig = _rig(p)
    k = ref.lqr_gain(rig, tuning.q_diag, tuning.r)
    c = ref.sliding_surface(rig, k)
    a_g, b_g = ref.augmented(rig)
    state, command = PlantState(-0.1, 0.2, -0.03, 0.5), 2.5
    x = np.array(state)
    law = transferred(kind, p, tuning, DT, state, command)
    if kind == 'ilqr':
        assert isinstance(law, IntegralLqr)
        expected = (-command - k[:4] @ x) / k[4]
    else:
        assert isinstance(law, IntegralSlidingMode)
        r = -command * float(c @ b_g[:, 0]) - float((c @ a_g)[:4] @ x)
        s = math.copysign((abs(r) / tuning.k_sw) ** (1.0 / tuning.alpha), r)
        expected = (s - c[:4] @ x) / c[4]
    assert law.integral_m_s == pytest.approx(expected, rel=1e-9)
    assert law.output(state, law.integral_m_s) == pytest.approx(command, abs=1e-9)
    fresh = transferred(kind, p, tuning, DT, None, command)
    assert type(fresh) is type(law) and fresh.integral_m_s == 0.0


def test_a_transfer_that_overflows_is_refused() -> None:
    p, tuning, state = PhysicalParameters(), ControllerConfig(), PlantState(0.01, 0.0, 0.02, 0.0)
    with pytest.raises(DesignError, match='the bumpless transfer to this design gives an '
                                          'integral state of inf m s and u = inf m/s'):
        transferred('ilqr', p, tuning, DT, state, 1e308)
    with pytest.raises(DesignError, match='the bumpless transfer to this design fails: '):
        transferred('smc', p, tuning, DT, state, -1e308)


# Gain design


@pytest.mark.parametrize('eigenvalue', [0.0, 1e-13, -1e-13, -1e-12])
def test_a_marginal_mode_out_of_reach_of_the_input_is_not_stabilizable(
        eigenvalue: float) -> None:
    """PBH: a mode on the imaginary axis (within 1e-12 /s) that b cannot move is an error."""
    a = np.diag([eigenvalue, -1.0])
    with pytest.raises(DesignError, match='not stabilizable'):
        _check_stabilizable(a, np.array([[0.0], [1.0]]))
    _check_stabilizable(a, np.array([[1.0], [0.0]]))


def test_an_unstable_mode_the_input_barely_reaches_counts_as_out_of_reach() -> None:
    """PBH rank with tolerance 1e-9: a coupling of 1e-10 does not make a mode controllable.

    Stabilising it would take gains of the order of 1e10, so it is reported, not designed.
    """
    a = np.diag([1.0, -1.0])
    with pytest.raises(DesignError, match=r'mode at 1 1/s cannot be moved \(PBH rank 1 < 2\)'):
        _check_stabilizable(a, np.array([[1e-10], [1.0]]))
    _check_stabilizable(a, np.array([[1e-6], [1.0]]))


def test_an_unweighted_integral_state_is_not_a_stabilizing_design() -> None:
    """With q_5 = 0 the integral of x is an undamped integrator: its pole stays at 0."""
    tuning = dataclasses.replace(ControllerConfig(), q_diag=(0.01, 0.001, 0.05, 0.002, 0.0))
    with pytest.raises(DesignError, match='LQR design is not stabilizing: closed-loop poles'):
        design_ilqr(PhysicalParameters(), tuning)


def test_an_indefinite_state_weight_is_rejected_with_its_poles_on_one_line() -> None:
    """q_x = -1 rewards cart motion: the Riccati solution has a pole at +25.5 1/s.

    The message lists the closed-loop poles to 3 digits, real ones without "+0j"; they
    are checked against the poles of scipy's ARE solution (test/reference_loop.py model).
    """
    q = (-1.0, 0.0, 0.0, 0.0, 0.0)
    tuning = dataclasses.replace(ControllerConfig(), q_diag=q)
    with pytest.raises(DesignError) as caught:
        design_ilqr(PhysicalParameters(), tuning)
    message = str(caught.value)
    prefix = 'LQR design is not stabilizing: closed-loop poles ['
    assert message.startswith(prefix) and '\n' not in message
    listed, _, limit = message[len(prefix):].partition('] (every real part must be below -')
    assert limit.endswith(' 1/s)')
    entries = listed.split(', ')
    assert not any('j' in e for e in entries)  # all five are real here
    got = sorted(float(e) for e in entries)
    a, b = ref.augmented(_rig(PhysicalParameters()))
    k = (b.T @ solve_continuous_are(a, b, np.diag(q), np.array([[1.0]]))).ravel()
    expected = sorted(np.linalg.eigvals(a - b @ k[None, :]).real)
    assert len(got) == 5 and max(got) > 0.0
    for g, e in zip(got, expected, strict=True):
        assert g == pytest.approx(e, rel=5e-3, abs=1e-12)  # 3 significant digits


def test_a_failed_riccati_solution_is_reported_on_one_line_with_q_and_r() -> None:
    """R = 0: python-control cannot invert R; its reason follows the weights."""
    tuning = dataclasses.replace(ControllerConfig(), r=0.0)
    with pytest.raises(DesignError) as caught:
        design_ilqr(PhysicalParameters(), tuning)
    reason = ' '.join(str(caught.value.__cause__).split())
    assert reason
    assert str(caught.value) == ('LQR design failed for Q = diag(0.01, 0.001, 0.05, 0.002, '
                                 f'0.1), R = 0.0: {reason}')


def test_a_design_that_leaves_the_cart_unregulated_is_rejected() -> None:
    """Q = 0 weights neither the cart nor the integral: their poles stay at 0 (+- rounding).

    The range of q_diag admits zeros, so this design is reachable from a YAML file. The
    gains on x, x_dot and the integral come out at 1e-19 to 1e-42, and rounding puts the
    cart's poles at -2.7e-17 +- 7.2e-10j and -3.4e-24: on the stable side of 0.0, but far
    inside the margin.
    """
    tuning = dataclasses.replace(ControllerConfig(), q_diag=(0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(DesignError, match='not stabilizing') as caught:
        design_ilqr(PhysicalParameters(), tuning)
    assert str(caught.value).endswith(' 1/s)')


def test_a_slow_but_stable_integral_mode_is_accepted() -> None:
    """q_5 = 1e-8 gives a slow integral pole, well outside the margin: a real design."""
    tuning = dataclasses.replace(ControllerConfig(), q_diag=(0.01, 0.001, 0.05, 0.002, 1e-8))
    design = design_ilqr(PhysicalParameters(), tuning)
    slowest = float(np.max(design.closed_loop_poles.real))
    assert -1.0 < slowest < -100 * stability_bound(design.closed_loop_poles)


@pytest.mark.parametrize(('poles', 'stable'), [
    ([-1e-9], False),  # on the bound (1e-9 x max(1, 1e-9)): not inside it
    ([-1.01e-9], True),
    ([-1e-10, -0.5], False),  # the bound stays 1e-9 for poles slower than 1 1/s
    ([-1.8e-9, -1.5], True),  # 1.5e-9 below 2 1/s: the magnitude counts from 1 1/s
    ([-1.4e-9, -1.5], False),
    ([-5e-9, -10.0], False),  # 1e-8: the bound grows with the fastest pole
    ([-1.1e-8, -10.0], True),
    ([-1.0 + 10.0j, -1.0 - 10.0j], True),  # |p| = 10.05, not the real part, sets it
    ([-1e-8 + 20.0j, -1e-8 - 20.0j], False),
    ([-1.0, complex('nan')], False),
    ([-1.0, 1e-17], False),
])
def test_the_stability_bound_is_relative_to_the_fastest_pole(poles: list[complex],
                                                              stable: bool) -> None:
    values = np.asarray(poles, dtype=complex)
    assert is_stable(values) is stable
    if np.all(np.isfinite(values)):
        expected = STABILITY_MARGIN * max(1.0, float(np.max(np.abs(values))))
        assert stability_bound(values) == expected


def test_the_sliding_surface_design_logs_the_surface_and_its_residual(
        caplog: pytest.LogCaptureFixture) -> None:
    """The debug log gives c (eq. 13) and c A_g - k = (0, 0, 0, 0, -k_5)."""
    p, tuning = PhysicalParameters(), ControllerConfig()
    rig = _rig(p)
    k = ref.lqr_gain(rig, tuning.q_diag, tuning.r)
    with caplog.at_level(logging.DEBUG, logger='cip_ros.core.design'):
        design_sliding_surface(p, tuning)
    records = [r for r in caplog.records if r.name == 'cip_ros.core.design']
    assert len(records) == 1
    message = records[0].getMessage()
    assert message.startswith('sliding surface c = [')
    assert ', residual c A_g - k = [' in message
    args = records[0].args
    assert isinstance(args, tuple) and len(args) == 2
    c, residual = (np.asarray(a, dtype=float) for a in args)
    np.testing.assert_allclose(c, ref.sliding_surface(rig, k), rtol=1e-9)
    np.testing.assert_allclose(residual, [0.0, 0.0, 0.0, 0.0, -k[4]], rtol=1e-9, atol=1e-12)


# Estimation


@pytest.mark.parametrize('estimator', ['kalman', 'difference'])
@pytest.mark.parametrize(('measured', 'accel', 'shown'), [
    ((math.nan, 0.0), 0.0, r'\(nan, 0\.0\), 0\.0'),
    ((0.0, math.inf), 0.0, r'\(0\.0, inf\), 0\.0'),
    ((0.0, 0.0), -math.inf, r'\(0\.0, 0\.0\), -inf'),
])
def test_estimators_reject_a_non_finite_input_and_name_it(
        estimator: str, measured: tuple[float, float], accel: float, shown: str) -> None:
    tuning = dataclasses.replace(EstimatorConfig(), estimator_type=estimator)
    est = make_estimator(PhysicalParameters(), tuning, EncoderConfig(), DT)
    est.update(JointPositions(0.01, 0.02), 0.0)
    with pytest.raises(MessageError, match=f'estimator input {shown} is not finite'):
        est.update(JointPositions(*measured), accel)


def test_a_zero_sample_time_is_rejected_by_the_estimators() -> None:
    match = r'sample time dt = 0\.0 s must be > 0'
    with pytest.raises(ConfigError, match=match):
        design_kalman(PhysicalParameters(), EstimatorConfig(), EncoderConfig(), 0.0)
    with pytest.raises(ConfigError, match=match):
        DifferenceEstimator(EstimatorConfig(), 0.0)


def test_kalman_design_holds_the_documented_matrices() -> None:
    """b_d is (4, 1), C picks x and theta, L = A_d M is the predictor form of the filter."""
    p, e, enc = PhysicalParameters(), EstimatorConfig(), EncoderConfig()
    design = design_kalman(p, e, enc, DT)
    expected = ref.kalman(_rig(p), DT, e.cart_accel_noise_m_s2, e.pendulum_accel_noise_rad_s2,
                          enc.cart_counts_per_m, enc.pendulum_counts_per_rev)
    assert design.b_d.shape == (4, 1)
    np.testing.assert_allclose(design.b_d[:, 0], expected.b_d, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(design.c, [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    assert design.predictor_gain.shape == (4, 2)
    np.testing.assert_allclose(design.predictor_gain, expected.a_d @ expected.gain, rtol=1e-7,
                               atol=1e-12)


def test_a_kalman_filter_without_cart_process_noise_cannot_be_designed() -> None:
    """Q = 0 on the cart's double integrator: the Riccati equation has no finite solution."""
    tuning = dataclasses.replace(EstimatorConfig(), cart_accel_noise_m_s2=0.0)
    with pytest.raises(DesignError) as caught:
        design_kalman(PhysicalParameters(), tuning, EncoderConfig(), DT)
    reason = ' '.join(str(caught.value.__cause__).split())
    assert reason and str(caught.value) == f'Kalman design failed: {reason}'


def test_make_estimator_builds_the_configured_estimator() -> None:
    """'difference' gives the first-order lag of its cutoff: v_1 = (1 - e^(-2 pi f dt)) s."""
    p, enc = PhysicalParameters(), EncoderConfig()
    kalman = make_estimator(p, EstimatorConfig(), enc, DT)
    assert isinstance(kalman, KalmanEstimator)
    cutoff, dt, slope = 12.0, 0.002, 0.3
    tuning = dataclasses.replace(EstimatorConfig(), estimator_type='difference',
                                 difference_cutoff_hz=cutoff)
    diff = make_estimator(p, tuning, enc, dt)
    assert isinstance(diff, DifferenceEstimator)
    diff.update(JointPositions(0.0, 0.0), 0.0)
    out = diff.update(JointPositions(slope * dt, 0.0), 0.0)
    assert out.cart_velocity_m_s == pytest.approx(
        slope * (1.0 - math.exp(-2.0 * math.pi * cutoff * dt)), rel=1e-12)
    bad = dataclasses.replace(EstimatorConfig(), estimator_type='luenberger')
    with pytest.raises(ConfigError, match="estimator.estimator_type = 'luenberger' is not one "
                                          'of kalman, difference'):
        make_estimator(p, bad, enc, DT)


def test_difference_estimator_starts_and_restarts_at_the_measured_positions() -> None:
    est = DifferenceEstimator(EstimatorConfig(), DT)
    assert tuple(est.update(JointPositions(0.12, -0.04), 0.0)) == (0.12, 0.0, -0.04, 0.0)
    est.update(JointPositions(0.13, -0.03), 0.0)
    est.reset()
    assert tuple(est.update(JointPositions(-0.2, 0.05), 0.0)) == (-0.2, 0.0, 0.05, 0.0)


def test_kalman_filter_at_rest_at_zero_stays_exactly_at_zero() -> None:
    """Zero state, zero input and zero innovations are a fixed point of the recursion."""
    est = KalmanEstimator(PhysicalParameters(), EstimatorConfig(), EncoderConfig(), DT)
    for _ in range(20):
        assert tuple(est.update(JointPositions(0.0, 0.0), 0.0)) == (0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize('moving', ['cart', 'pendulum'])
def test_kalman_filter_keeps_the_cart_and_the_pendulum_apart(moving: str) -> None:
    """With u = 0, a part at rest at 0 is not excited by the other one.

    The model, the noise and the measurements are decoupled, so the gain's cross terms are
    zero in exact arithmetic; the solver leaves them below 1e-10 of the direct terms.
    """
    est = KalmanEstimator(PhysicalParameters(), EstimatorConfig(), EncoderConfig(), DT)
    for k in range(200):
        y = 0.2 * math.sin(0.05 * k)
        out = est.update(JointPositions(*((y, 0.0) if moving == 'cart' else (0.0, y))), 0.0)
        still = out[2:] if moving == 'cart' else out[:2]
        assert max(abs(v) for v in still) < 1e-10 * max(1.0, abs(y))


# Stepper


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


# Encoders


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


# Plant effects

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


# Metrics


def test_default_settling_bands_and_steady_window() -> None:
    """Bands of 5 mm and 5 mrad, steady range over the last 10 s.

    0.1 e^(-t) is inside 0.005 from t = ln 20 on and 0.1 e^(-2 t) from ln(20) / 2.
    """
    t = np.arange(30001) * DT
    m = compute_metrics(t, 0.1 * np.exp(-t), 0.1 * np.exp(-2.0 * t), np.zeros_like(t))
    assert m.settling_time_x_s == pytest.approx(math.ceil(math.log(20.0) / DT) * DT, abs=1e-9)
    assert m.settling_time_theta_s == pytest.approx(
        math.ceil(math.log(20.0) / 2.0 / DT) * DT, abs=1e-9)
    coarse = np.arange(31.0)
    m = compute_metrics(coarse, -0.1 * np.exp(-coarse / 5.0), np.zeros(31), np.zeros(31))
    assert m.steady_x_min_m == pytest.approx(-0.1 * math.exp(-4.0), rel=1e-12)  # t = 20 s


def test_response_figures_of_closed_form_signals() -> None:
    """Peaks, settling times and the steady ranges, on a 1 s grid where t = 20 is a sample."""
    t = np.arange(31.0)
    x = -0.1 * np.exp(-t / 5.0)                 # min at t = 0, outside the last 10 s
    theta = 0.2 * np.exp(-t / 5.0) * np.cos(np.pi * t)
    m = compute_metrics(t, x, theta, np.ones(31), x_band_m=0.01, theta_band_rad=0.001,
                        steady_window_s=10.0)
    assert m.peak_angle_rad == pytest.approx(0.2, rel=1e-12)
    # |x| <= 0.01 from t = 5 ln 10 = 11.5 s: the first sample inside is t = 12.
    assert m.settling_time_x_s == 12.0
    # |theta| <= 0.001 from t = 5 ln 200 = 26.5 s on: t = 27.
    assert m.settling_time_theta_s == 27.0
    # The last 10 s include t = 20: x from -0.1 e^-4 (t = 20) to -0.1 e^-6 (t = 30).
    assert (m.steady_x_min_m, m.steady_x_max_m) == pytest.approx(
        (-0.1 * math.exp(-4.0), -0.1 * math.exp(-6.0)), rel=1e-12)
    # theta alternates sign: -0.2 e^-4.2 at t = 21, +0.2 e^-4 at t = 20.
    assert (m.steady_theta_min_rad, m.steady_theta_max_rad) == pytest.approx(
        (-0.2 * math.exp(-21.0 / 5.0), 0.2 * math.exp(-4.0)), rel=1e-12)


def test_the_window_is_reported_by_its_first_and_last_sample() -> None:
    t = np.arange(101) * 0.1
    z = np.zeros_like(t)
    m = compute_metrics(t, z, z, z, start_s=2.05, end_s=7.95)
    assert (m.start_s, m.end_s) == (t[21], t[79])
    assert m.iac == 0.0


def test_the_window_takes_samples_within_1e_9_s_of_its_ends() -> None:
    """Sample times k dt are rounded: a sample 1e-9 s outside the window still belongs."""
    lo, hi = 1.0, 2.0
    t = np.array([lo - 0.5, lo - 1e-9, 1.5, hi + 1e-9, hi + 0.5])
    x = np.array([100.0, 1.0, 1.0, 1.0, 100.0])
    z = np.zeros_like(t)
    m = compute_metrics(t, x, z, z, start_s=lo, end_s=hi)
    assert (m.start_s, m.end_s) == (lo - 1e-9, hi + 1e-9)
    assert m.peak_cart_m == 1.0
    assert m.iae_x == pytest.approx(1.0 + 2e-9, rel=1e-12)


def test_two_samples_make_a_window() -> None:
    m = compute_metrics([0.0, 2.0], [1.0, 3.0], [0.0, 0.0], [0.0, -1.0])
    assert (m.iae_x, m.iac) == (4.0, 1.0)  # trapezoids (1 + 3) / 2 * 2 and 1 / 2 * 2


def test_errors_are_measured_from_the_references() -> None:
    t = [0.0, 1.0, 2.0]
    m = compute_metrics(t, [0.3] * 3, [0.05] * 3, [0.0] * 3, x_ref_m=0.1, theta_ref_rad=0.02)
    assert m.iae_x == pytest.approx(0.4, rel=1e-12)       # |0.3 - 0.1| over 2 s
    assert m.iae_theta == pytest.approx(0.06, rel=1e-12)  # |0.05 - 0.02| over 2 s
    assert m.peak_cart_m == pytest.approx(0.2, rel=1e-12)
    assert m.peak_angle_rad == pytest.approx(0.03, rel=1e-12)


@pytest.mark.parametrize('name', ['x', 'theta', 'u'])
def test_a_non_finite_sample_is_reported_with_its_signal(name: str) -> None:
    signals = {'x': np.zeros(5), 'theta': np.zeros(5), 'u': np.zeros(5)}
    signals[name][2] = math.inf
    with pytest.raises(ConfigError, match=f'^signal {name} holds non-finite values'):
        compute_metrics(np.arange(5.0), signals['x'], signals['theta'], signals['u'])


def test_single_precision_and_integer_samples_are_evaluated_in_double_precision() -> None:
    """float32 samples (as a message may carry them) give the indices of their float64 values."""
    t = (np.arange(20001) * DT).astype(np.float32)
    x = (0.1 * np.sin(7.0 * t)).astype(np.float32)
    theta = (0.05 * np.cos(3.0 * t)).astype(np.float32)
    u = (2.0 * np.sin(t)).astype(np.float32)
    # A window of 0.1 s, not a float32 number: its start is compared in double precision.
    got = compute_metrics(t, x, theta, u, steady_window_s=0.1).as_dict()
    want = compute_metrics(*(s.astype(np.float64) for s in (t, x, theta, u)),
                           steady_window_s=0.1).as_dict()
    assert got == want
    ints = compute_metrics([0, 1, 2, 3], [1, -2, 3, 0], [0, 1, 0, 0], [4, 4, 4, 4]).as_dict()
    floats = compute_metrics([0.0, 1.0, 2.0, 3.0], [1.0, -2.0, 3.0, 0.0],
                             [0.0, 1.0, 0.0, 0.0], [4.0] * 4).as_dict()
    assert ints == floats


def test_an_error_exactly_at_the_band_is_inside_it() -> None:
    t = np.arange(5.0)
    assert settling_time(t, np.array([0.5, 0.25, 0.25, 0.25, 0.25]), 0.25) == 1.0


def test_as_dict_holds_every_index_and_survives_json() -> None:
    t = np.arange(100) * 0.1
    m = compute_metrics(t, np.ones_like(t), np.zeros_like(t), np.zeros_like(t))
    d = m.as_dict()
    assert list(d) == [f.name for f in dataclasses.fields(Metrics)]
    assert d == {f.name: getattr(m, f.name) for f in dataclasses.fields(Metrics)}
    assert d['settling_time_x_s'] == math.inf
    assert json.loads(json.dumps(d))['iae_x'] == pytest.approx(9.9, rel=1e-12)
