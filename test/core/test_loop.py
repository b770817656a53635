"""Metrics, estimators and the closed loop."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import reference_loop as ref

from cip_ros.core.config import Config
from cip_ros.core.errors import ConfigError
from cip_ros.core.metrics import compute_metrics, settling_time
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


def test_settling_time_is_exact_to_the_sample() -> None:
    t = np.arange(10000) * 0.001
    e = 0.1 * np.exp(-t)
    # |e| <= 0.005 from t = ln(20) = 2.99573 s on: the first sample inside is t[2996].
    last_outside = int(np.flatnonzero(np.abs(e) > 0.005)[-1])
    assert last_outside == 2995 and t[2995] < math.log(20.0) <= t[2996]
    assert settling_time(t, e, 0.005) == t[2996]
    # A single late excursion moves it to the sample after that excursion.
    e2 = e.copy()
    e2[7000] = -0.0051
    assert settling_time(t, e2, 0.005) == t[7001]
    # From a later start the time counts from t[0] of the window.
    assert settling_time(t[1000:], e[1000:], 0.005) == t[2996] - t[1000]
    assert settling_time(t, np.ones_like(t), 0.5) == math.inf
    assert settling_time(t, np.zeros_like(t), 0.5) == 0.0
    assert settling_time(t, np.r_[np.zeros(9999), 1.0], 0.5) == math.inf


def test_metrics_reject_bad_signals() -> None:
    t = np.arange(5.0)
    with pytest.raises(ConfigError, match='as long as t'):
        compute_metrics(t, np.zeros(4), np.zeros(5), np.zeros(5))
    with pytest.raises(ConfigError, match='non-finite'):
        compute_metrics(t, np.array([0, 1, np.nan, 0, 0]), np.zeros(5), np.zeros(5))
    with pytest.raises(ConfigError, match='at least 2'):
        compute_metrics(t, np.zeros(5), np.zeros(5), np.zeros(5), start_s=10.0)


@pytest.mark.parametrize('controller', ['ilqr', 'smc'])
@pytest.mark.parametrize('sensors', ['ideal', 'encoders'])
def test_both_controllers_balance_from_the_papers_initial_state(
        controller: str, sensors: str, stabilization: Scenario) -> None:
    """Balanced after 30 s, with the indices of an independent implementation.

    The reference is test/reference_loop.py (scipy's Riccati solvers, its own integrator and
    Kalman filter). With ideal sensors the two agree to ~1e-12 over the whole run. With
    quantised encoders the loop is chaotic: a difference of 1e-12 rad grows through the
    encoders' rounding to 1e-6 within about 3.5 s and the limit cycle's phase then differs
    (a change of theta_0 by 1e-12 rad moves the 50 s IAE_x by up to 10 %). So the
    encoder runs are pinned over the first 3 s, where the transient is deterministic, and
    the whole run only needs to balance.
    """
    cfg = with_controller(Config(), controller)
    run = run_closed_loop(cfg, stabilization, sensors=sensors, duration_s=30.0)
    assert run.fell_at_s is None
    last = run.true_state[-2000:]
    assert np.max(np.abs(last[:, 2])) < 0.01
    assert np.max(np.abs(last[:, 0])) < 0.06
    window = 30.0 if sensors == 'ideal' else 3.0
    reference = ref.run(controller, window, sensors=sensors)
    got = run.metrics(0.0, window)
    for name, value in reference.indices().items():
        assert getattr(got, name) == pytest.approx(value, rel=1e-9 if sensors == 'ideal'
                                                   else 1e-6), name


def test_smc_beats_ilqr_on_cart_error_with_ideal_sensors(stabilization: Scenario) -> None:
    runs = {c: run_closed_loop(with_controller(Config(), c), stabilization, sensors='ideal')
            for c in ('ilqr', 'smc')}
    m = {c: r.metrics() for c, r in runs.items()}
    assert m['smc'].iae_x < 0.6 * m['ilqr'].iae_x
    assert m['smc'].iae_theta == pytest.approx(m['ilqr'].iae_theta, rel=0.25)
    assert m['smc'].peak_cart_m < m['ilqr'].peak_cart_m


def test_simulate_json() -> None:
    out = subprocess.run([sys.executable, '-m', 'cip_ros.tools.simulate', 'stabilization',
                          '--controller', 'both', '--sensors', 'ideal', '--duration', '2',
                          '--json'], capture_output=True, text=True, check=True)
    rows = {row['controller']: row for row in json.loads(out.stdout)}
    assert set(rows) == {'ilqr', 'smc'}
    for controller, row in rows.items():
        assert row['duration_s'] == 2.0 and row['fell_at_s'] is None
        # Against the independent implementation (ideal sensors agree to ~1e-12).
        for name, value in ref.run(controller, 2.0).indices().items():
            assert row[name] == pytest.approx(value, rel=1e-9), (controller, name)


def test_simulate_reports_bad_arguments() -> None:
    out = subprocess.run([sys.executable, '-m', 'cip_ros.tools.simulate', 'stabilization',
                          '--alpha', '1.5'], capture_output=True, text=True)
    assert out.returncode == 2
    assert 'alpha = 1.5 must be < 1' in out.stderr
    out = subprocess.run([sys.executable, '-m', 'cip_ros.tools.simulate', 'nosuch'],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "scenario 'nosuch' is not defined" in out.stderr
