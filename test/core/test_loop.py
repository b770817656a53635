"""The offline closed loop: against an independent loop, the fused loop against the stages.

``run_closed_loop`` balances the pendulum with the indices of test/reference_loop.py, and
its fused loop (``_fused_loop``, the unit of sweeps and calibration) gives the floats of
``run_stepwise``, which calls the stage objects one after another as the node graph does,
on every scenario and with the stepper's limits clipping; ``simulate`` prints the same.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import reference_loop as ref

from cip_ros.core.config import Config, from_flat
from cip_ros.core.runner import run_closed_loop, run_stepwise, Trajectory, with_controller
from cip_ros.core.scenarios import load_scenarios, Scenario

SCENARIOS = load_scenarios()
LIMITS = {
    'paper': {},
    # Below what the paper's first second asks (|u| to 4.1 m/s^2, |x_dot| to 0.41 m/s):
    # the acceleration clips for 49 (ILQR) and 93 (SMC) samples, the rate for 380 to 560,
    # and both controllers still balance.
    'binding': {'stepper.max_acceleration_m_s2': 2.6, 'stepper.max_velocity_m_s': 0.38},
}
CASES = [('encoders', 'paper'), ('ideal', 'paper'), ('encoders', 'binding')]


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


def _window_s(scenario: Scenario) -> float:
    """The scenario's duration, cut 2 s after its last disturbance segment starts.

    Every segment then acts within the window (the paper's disturbance run: 72 of its
    100 s); a scenario without a disturbance runs 3 s, past the clipped first second.
    """
    starts = [segment.start_s for segment in scenario.disturbance.segments]
    return min(scenario.duration_s, max(starts) + 2.0) if starts else 3.0


@pytest.mark.parametrize(('sensors', 'limits'), CASES, ids=['-'.join(c) for c in CASES])
@pytest.mark.parametrize('controller', ['ilqr', 'smc'])
@pytest.mark.parametrize('name', list(SCENARIOS))
def test_the_fused_loop_gives_the_stage_objects_floats_on_every_scenario(
        name: str, controller: str, sensors: str, limits: str) -> None:
    """Every recorded signal of the fused loop equals the stage objects', to the last bit.

    The matched disturbance d_m is added before the stepper's limits, and with the
    'binding' limits the acceleration and the rate clip: a fused loop that drops d_m, or
    the clip of u + d_m to the acceleration limit, or the rate limit, differs in the first
    sample it acts on (and the disturbed runs drift apart by centimetres in 40 s).
    """
    scenario = SCENARIOS[name]
    config = from_flat({'controller_type': controller, **LIMITS[limits]}, Config())
    window = _window_s(scenario)
    fused = run_closed_loop(config, scenario, sensors=sensors, duration_s=window)
    stages = run_stepwise(config, scenario, sensors=sensors, duration_s=window)
    # What the comparison must see, so that it cannot pass on a run without it.
    assert stages.fell_at_s is None and len(stages.time_s) == round(window * 1000) + 1
    for segment in scenario.disturbance.segments:
        acting = (stages.time_s >= segment.start_s) & (stages.time_s < segment.end_s)
        assert np.count_nonzero(stages.disturbance_m_s2[acting]) > 1000, segment
    if limits == 'binding':
        assert np.any(stages.accel_limited) and np.any(stages.rate_limited)
    assert fused.fell_at_s == stages.fell_at_s
    for field in dataclasses.fields(Trajectory):
        got, want = getattr(fused, field.name), getattr(stages, field.name)
        if isinstance(want, np.ndarray):
            assert got.shape == want.shape, field.name
            np.testing.assert_array_equal(got, want, err_msg=field.name, strict=True)
        else:
            assert got == want, field.name
