"""The paper's indices (core.metrics, eqs. 22-24) on signals whose values are known in closed form.

IAE and IAC are trapezoid integrals, peaks are maxima of the error from the reference,
settling times the first sample after the last one outside the band, and the steady
ranges the extremes over the last window; a window takes the samples within 1e-9 s of
its ends.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from cip_ros.core.errors import ConfigError
from cip_ros.core.metrics import compute_metrics, Metrics, settling_time

DT = 0.001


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
