"""Metrics, estimators and the closed loop."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from cip_ros.core.config import Config, EncoderConfig, EstimatorConfig, PhysicalParameters
from cip_ros.core.errors import ConfigError
from cip_ros.core.estimation import design_kalman, DifferenceEstimator, KalmanEstimator
from cip_ros.core.metrics import compute_metrics, settling_time
from cip_ros.core.records import JointPositions
from cip_ros.core.runner import run_closed_loop, with_controller
from cip_ros.core.scenarios import Scenario


def test_metrics_on_closed_form_integrals() -> None:
    t = np.linspace(0.0, math.pi, 100001)
    m = compute_metrics(t, np.sin(t), -0.5 * np.ones_like(t), 2 * np.cos(t))
    assert m.iae_x == pytest.approx(2.0, rel=1e-8)           # int |sin| over [0, pi]
    assert m.iae_theta == pytest.approx(0.5 * math.pi, rel=1e-12)
    assert m.iac == pytest.approx(4.0, rel=1e-8)             # int |2 cos| over [0, pi]
    assert m.peak_cart_m == pytest.approx(1.0, rel=1e-9)
    w = compute_metrics(t, np.sin(t), np.zeros_like(t), np.zeros_like(t), start_s=0.0,
                        end_s=math.pi / 2)
    assert w.iae_x == pytest.approx(1.0, rel=1e-6)


def test_settling_time_of_an_exponential() -> None:
    t = np.arange(0.0, 10.0, 0.001)
    e = 0.1 * np.exp(-t)
    # |e| <= 0.005 from t = ln(20) on.
    assert settling_time(t, e, 0.005) == pytest.approx(math.log(20.0), abs=0.0011)
    assert settling_time(t, np.ones_like(t), 0.5) == math.inf
    assert settling_time(t, np.zeros_like(t), 0.5) == 0.0


def test_metrics_reject_bad_signals() -> None:
    t = np.arange(5.0)
    with pytest.raises(ConfigError, match='as long as t'):
        compute_metrics(t, np.zeros(4), np.zeros(5), np.zeros(5))
    with pytest.raises(ConfigError, match='non-finite'):
        compute_metrics(t, np.array([0, 1, np.nan, 0, 0]), np.zeros(5), np.zeros(5))
    with pytest.raises(ConfigError, match='at least 2'):
        compute_metrics(t, np.zeros(5), np.zeros(5), np.zeros(5), start_s=10.0)


def test_kalman_gain_relations() -> None:
    d = design_kalman(PhysicalParameters(), EstimatorConfig(), EncoderConfig(), 0.001)
    # Predictor gain of dlqe is A times the filter gain.
    np.testing.assert_allclose(d.predictor_gain, d.a_d @ d.filter_gain, rtol=1e-9, atol=1e-12)
    # The current-estimate error dynamics (I - M C) A are stable.
    eig = np.linalg.eigvals((np.eye(4) - d.filter_gain @ d.c) @ d.a_d)
    assert np.max(np.abs(eig)) < 1.0


def _true_trajectory(n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Linearised pendulum driven by a known acceleration, exactly discretised."""
    d = design_kalman(PhysicalParameters(), EstimatorConfig(), EncoderConfig(), dt)
    u = 0.5 * np.sin(np.arange(n) * dt * 3.0)
    x = np.zeros((n, 4))
    x[0] = (0.02, 0.1, 0.01, -0.05)
    for k in range(1, n):
        x[k] = d.a_d @ x[k - 1] + d.b_d[:, 0] * u[k - 1]
    return x, u


def test_kalman_converges_on_a_noiseless_run() -> None:
    dt = 0.001
    x, u = _true_trajectory(3000, dt)
    est = KalmanEstimator(PhysicalParameters(), EstimatorConfig(), EncoderConfig(), dt)
    out = np.array([est.update(JointPositions(x[k, 0], x[k, 2]), u[k - 1] if k else 0.0)
                    for k in range(len(x))])
    # Starts with zero velocity estimates, ends on the true state.
    assert abs(out[0, 1] - x[0, 1]) > 0.05
    np.testing.assert_allclose(out[-500:], x[-500:], atol=1e-6)


def test_difference_estimator_on_a_ramp() -> None:
    est = DifferenceEstimator(EstimatorConfig(difference_cutoff_hz=30.0), 0.001)
    for k in range(1000):
        s = est.update(JointPositions(0.2 * k * 0.001, -0.3 * k * 0.001), 0.0)
    assert s.cart_velocity_m_s == pytest.approx(0.2, rel=1e-9)
    assert s.pendulum_rate_rad_s == pytest.approx(-0.3, rel=1e-9)


@pytest.mark.parametrize('controller', ['ilqr', 'smc'])
@pytest.mark.parametrize('sensors', ['ideal', 'encoders'])
def test_both_controllers_balance_from_the_papers_initial_state(
        controller: str, sensors: str, stabilization: Scenario) -> None:
    cfg = with_controller(Config(), controller)
    run = run_closed_loop(cfg, stabilization, sensors=sensors, duration_s=30.0)
    assert run.fell_at_s is None
    last = run.true_state[-2000:]
    assert np.max(np.abs(last[:, 2])) < 0.01
    assert np.max(np.abs(last[:, 0])) < 0.06
    assert run.metrics().iae_x < 3.0


def test_smc_beats_ilqr_on_cart_error_with_ideal_sensors(stabilization: Scenario) -> None:
    runs = {c: run_closed_loop(with_controller(Config(), c), stabilization, sensors='ideal')
            for c in ('ilqr', 'smc')}
    m = {c: r.metrics() for c, r in runs.items()}
    assert m['smc'].iae_x < 0.6 * m['ilqr'].iae_x
    assert m['smc'].iae_theta == pytest.approx(m['ilqr'].iae_theta, rel=0.25)
    assert m['smc'].peak_cart_m < m['ilqr'].peak_cart_m


def test_simulate_json() -> None:
    out = subprocess.run([sys.executable, '-m', 'cip_ros.tools.simulate', 'stabilization',
                          '--controller', 'smc', '--duration', '2', '--json'],
                         capture_output=True, text=True, check=True)
    rows = json.loads(out.stdout)
    assert rows[0]['controller'] == 'smc'
    assert {'iae_x', 'iae_theta', 'iac'} <= rows[0].keys()
    assert rows[0]['paper']['iae_x'] == 0.6233


def test_simulate_reports_bad_arguments() -> None:
    out = subprocess.run([sys.executable, '-m', 'cip_ros.tools.simulate', 'stabilization',
                          '--alpha', '1.5'], capture_output=True, text=True)
    assert out.returncode == 2
    assert 'alpha = 1.5 must be < 1' in out.stderr
    out = subprocess.run([sys.executable, '-m', 'cip_ros.tools.simulate', 'nosuch'],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "scenario 'nosuch' is not defined" in out.stderr
