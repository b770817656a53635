"""The estimators against an independent design and closed-form responses.

The reference Kalman filter (test/reference_loop.py) is built from the documented noise
model with scipy's ``expm`` and ``solve_discrete_are``, not with python-control; every
``update()`` is checked against the current-estimate recursion written out here. The
factory, the starts and restarts and the rejected inputs are checked for the documented
rule and message.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import reference_loop as ref

from cip_ros.core.config import Config, EncoderConfig, EstimatorConfig, PhysicalParameters
from cip_ros.core.errors import ConfigError, DesignError, MessageError
from cip_ros.core.estimation import (
    design_kalman,
    DifferenceEstimator,
    KalmanEstimator,
    make_estimator,
)
from cip_ros.core.records import EncoderCounts, JointPositions
from cip_ros.core.safety import ArmingLimits, ArmingSupervisor
from cip_ros.core.sensors import Encoders

CASES = [
    # (physical parameters, estimator tuning, encoders, dt)
    (PhysicalParameters(), EstimatorConfig(), EncoderConfig(), 0.001),
    (PhysicalParameters(pendulum_mass_kg=0.25, half_length_m=0.3, inertia_kg_m2=0.004,
                        damping_n_m_s=0.01),
     EstimatorConfig(cart_accel_noise_m_s2=0.5, pendulum_accel_noise_rad_s2=0.02),
     EncoderConfig(cart_counts_per_m=20000.0, pendulum_counts_per_rev=4096.0), 0.002),
    (PhysicalParameters(), EstimatorConfig(cart_accel_noise_m_s2=0.002,
                                           pendulum_accel_noise_rad_s2=2.0),
     EncoderConfig(), 0.0005),
]


DT = 0.001


def _rig(p: PhysicalParameters) -> ref.Rig:
    return ref.Rig(p.gravity_m_s2, p.pendulum_mass_kg, p.half_length_m, p.inertia_kg_m2,
                   p.damping_n_m_s)


def _reference(p: PhysicalParameters, e: EstimatorConfig, enc: EncoderConfig,
               dt: float) -> ref.KalmanReference:
    return ref.kalman(_rig(p), dt, e.cart_accel_noise_m_s2, e.pendulum_accel_noise_rad_s2,
                      enc.cart_counts_per_m, enc.pendulum_counts_per_rev)


@pytest.mark.parametrize('case', range(len(CASES)))
def test_kalman_design_equals_an_independent_design(case: int) -> None:
    p, e, enc, dt = CASES[case]
    design = design_kalman(p, e, enc, dt)
    expected = _reference(p, e, enc, dt)
    np.testing.assert_allclose(design.a_d, expected.a_d, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(design.b_d[:, 0], expected.b_d, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(design.prior_covariance, expected.prior_covariance, rtol=1e-7,
                               atol=1e-22)
    np.testing.assert_allclose(design.filter_gain, expected.gain, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize('case', range(len(CASES)))
def test_each_update_is_one_predict_correct_step(case: int) -> None:
    p, e, enc, dt = CASES[case]
    reference = _reference(p, e, enc, dt)
    est = KalmanEstimator(p, e, enc, dt)
    rng = np.random.default_rng(case)
    c = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    y0 = rng.uniform(-0.2, 0.2, 2)
    first = est.update(JointPositions(*y0), 123.0)  # the input is not used at the first
    np.testing.assert_array_equal(first, (y0[0], 0.0, y0[1], 0.0))
    x = np.array(first, dtype=float)
    for _ in range(200):
        y = x[[0, 2]] + rng.normal(0.0, 1e-3, 2)
        u = float(rng.uniform(-20.0, 20.0))
        got = np.array(est.update(JointPositions(*y), u))
        predicted = reference.a_d @ x + reference.b_d * u
        expected = predicted + reference.gain @ (y - c @ predicted)
        np.testing.assert_allclose(got, expected, rtol=1e-7, atol=1e-10)
        x = got


def test_reset_forgets_the_state() -> None:
    est = KalmanEstimator(PhysicalParameters(), EstimatorConfig(), EncoderConfig(), 0.001)
    est.update(JointPositions(0.1, 0.05), 0.0)
    est.update(JointPositions(0.2, 0.06), 5.0)
    est.reset()
    assert tuple(est.update(JointPositions(-0.3, 0.01), 7.0)) == (-0.3, 0.0, 0.01, 0.0)


@pytest.mark.parametrize('cutoff_hz', [5.0, 30.0, 100.0])
def test_difference_estimator_velocity_step_is_a_first_order_lag(cutoff_hz: float) -> None:
    """A position ramp from rest gives the sampled first-order lag of a velocity step.

    v_n = s (1 - exp(-2 pi f_c n dt)), n samples after the ramp starts.
    """
    dt, slope, start = 0.001, 0.2, 50
    est = DifferenceEstimator(EstimatorConfig(difference_cutoff_hz=cutoff_hz), dt)
    velocities, rates = [], []
    for k in range(1000):
        x = slope * max(0, k - start) * dt
        s = est.update(JointPositions(x, -x), 0.0)
        velocities.append(s.cart_velocity_m_s)
        rates.append(s.pendulum_rate_rad_s)
    n = np.arange(1000) - start
    expected = np.where(n > 0, slope * (1.0 - np.exp(-2 * math.pi * cutoff_hz * n * dt)), 0.0)
    np.testing.assert_allclose(velocities, expected, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(rates, -expected, rtol=1e-9, atol=1e-15)


def test_difference_estimator_passes_positions_and_integrates_a_step_to_its_height() -> None:
    dt, height = 0.001, 0.01
    est = DifferenceEstimator(EstimatorConfig(difference_cutoff_hz=10.0), dt)
    out = [est.update(JointPositions(height if k >= 10 else 0.0, 0.0), 0.0)
           for k in range(3000)]
    assert [s.cart_position_m for s in out[8:12]] == [0.0, 0.0, height, height]
    # The velocity estimate of a position step integrates to the step (unit DC gain).
    assert sum(s.cart_velocity_m_s for s in out) * dt == pytest.approx(height, rel=1e-9)


@pytest.mark.parametrize('kind', ['kalman', 'difference'])
def test_a_hanging_pendulum_across_the_wrap_reads_hanging_not_upright(kind: str) -> None:
    """Counts flickering across +-pi: the estimate stays at +-pi, slow, and arming refuses.

    Taken as they come, +pi and -pi in turn would average to an upright, still 0 rad.
    """
    config = Config()
    tuning = dataclasses.replace(config.estimator, estimator_type=kind)
    estimator = make_estimator(config.model, tuning, config.encoder, config.dt_s)
    encoders = Encoders(config.encoder)
    half = int(config.encoder.pendulum_counts_per_rev // 2)
    state = None
    for k in range(2000):
        counts = EncoderCounts(0, half + 1 if k % 2 else half - 1)  # across +-pi in turn
        positions = encoders.to_positions(counts)
        assert abs(abs(positions.pendulum_angle_rad) - math.pi) < 0.01
        state = estimator.update(positions, 0.0)
    assert state is not None
    assert abs(abs(state.pendulum_angle_rad) - math.pi) < 0.01
    assert abs(state.pendulum_rate_rad_s) < 2.0  # a 2-count flicker at 1 kHz, filtered
    supervisor = ArmingSupervisor(ArmingLimits.from_config(config.safety,
                                                           config.stepper.max_acceleration_m_s2))
    ok, message = supervisor.arm(state, 0.0)
    assert not ok and 'not upright' in message, message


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
