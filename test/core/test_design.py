"""Gain design and control laws against independent results.

The references are closed forms, python-control's and scipy's Riccati solutions, and the
second implementation in test/reference_loop.py (its LQR gain, sliding surface and
augmented model); the rejections are checked for the documented rule and message.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import control
import numpy as np
import pytest
import reference_loop as ref
from scipy.linalg import solve_continuous_are

from cip_ros.core.config import Config, ControllerConfig, PhysicalParameters
from cip_ros.core.controllers import (
    IntegralLqr,
    IntegralSlidingMode,
    make_controller,
    sgn,
    transferred,
)
from cip_ros.core.design import (
    _check_stabilizable,
    design_ilqr,
    design_sliding_surface,
    is_stable,
    stability_bound,
    STABILITY_MARGIN,
)
from cip_ros.core.errors import ConfigError, DesignError, MessageError
from cip_ros.core.model import augmented_model, nonlinear_system
from cip_ros.core.records import PlantState

DT = 0.001
CONTROLLERS = [IntegralLqr, IntegralSlidingMode]


def _rig(p: PhysicalParameters) -> ref.Rig:
    return ref.Rig(p.gravity_m_s2, p.pendulum_mass_kg, p.half_length_m, p.inertia_kg_m2,
                   p.damping_n_m_s)


def test_augmented_model_matches_eqs_3_4() -> None:
    p = PhysicalParameters()
    j = p.inertia_kg_m2 + p.pendulum_mass_kg * p.half_length_m**2
    a, b = augmented_model(p)
    assert a[3, 2] == pytest.approx(p.half_length_m * p.gravity_m_s2 * p.pendulum_mass_kg / j)
    assert a[3, 3] == pytest.approx(-p.damping_n_m_s / j)
    assert b[3, 0] == pytest.approx(-p.half_length_m * p.pendulum_mass_kg / j)
    assert a[4, 0] == 1.0 and a[0, 1] == 1.0 and a[2, 3] == 1.0
    assert np.all(a[:, 4] == 0.0)


def test_linearised_nonlinear_model_equals_augmented_model() -> None:
    p = PhysicalParameters()
    lin = control.linearize(nonlinear_system(p), np.zeros(4), np.zeros(1))
    a, b = augmented_model(p)
    np.testing.assert_allclose(lin.A, a[:4, :4], atol=1e-6)
    np.testing.assert_allclose(lin.B, b[:4], atol=1e-6)


def test_scalar_lqr_closed_form() -> None:
    # x' = a x + b u, cost q x^2 + r u^2: p = r (a + sqrt(a^2 + b^2 q / r)) / b^2.
    a, b, q, r = 1.3, 0.7, 2.0, 0.5
    k, p, _ = control.lqr([[a]], [[b]], [[q]], [[r]])
    p_closed = r * (a + math.sqrt(a**2 + b**2 * q / r)) / b**2
    assert p[0, 0] == pytest.approx(p_closed, rel=1e-10)
    assert k[0, 0] == pytest.approx(b * p_closed / r, rel=1e-10)  # eq. (14)


def test_ilqr_design_solves_the_riccati_equation() -> None:
    c = Config()
    d = design_ilqr(c.model, c.controller)
    assert d.riccati_residual < 1e-10
    q, r = np.diag(c.controller.q_diag), c.controller.r
    res = d.a_g.T @ d.p + d.p @ d.a_g + q - d.p @ d.b_g @ d.b_g.T @ d.p / r
    assert np.max(np.abs(res)) < 1e-10
    np.testing.assert_allclose(d.k, (d.b_g.T @ d.p / r).ravel(), rtol=1e-12)  # eq. (14)
    assert np.all(np.linalg.eigvalsh(d.p) > 0)
    poles = np.linalg.eigvals(d.a_g - d.b_g @ d.k[None, :])
    assert np.max(poles.real) < 0
    np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(d.closed_loop_poles),
                               atol=1e-9)


def test_sliding_surface_of_eq_13() -> None:
    c = Config()
    s = design_sliding_surface(c.model, c.controller)
    a, b = s.lqr.a_g, s.lqr.b_g
    assert float(s.c @ b[:, 0]) == pytest.approx(1.0, abs=1e-12)
    # c [A_g b_g] is [k 1] with the integral entry removed; the residual is -k_5 there.
    np.testing.assert_allclose(s.residual[:4], 0.0, atol=1e-12)
    assert s.residual[4] == pytest.approx(-s.lqr.k[4], rel=1e-12)
    np.testing.assert_allclose(s.c_a, s.c @ a, atol=1e-15)
    # Independent: minimum-norm least-squares solution of c [A_g b_g] = [k 1].
    lsq = np.linalg.lstsq(np.hstack([a, b]).T, np.append(s.lqr.k, 1.0), rcond=None)[0]
    np.testing.assert_allclose(s.c, lsq, rtol=1e-9)
    assert np.max(s.sliding_poles.real) < 0
    assert len(s.sliding_poles) == 4


def test_unstabilizable_pair_is_an_error() -> None:
    # An unstable mode the input cannot reach fails the PBH test.
    with pytest.raises(DesignError, match='not stabilizable'):
        _check_stabilizable(np.diag([1.0, -1.0]), np.array([[0.0], [1.0]]))
    _check_stabilizable(np.diag([1.0, -1.0]), np.array([[1.0], [0.0]]))


def test_sgn_is_the_papers() -> None:
    assert (sgn(2.0), sgn(-0.1), sgn(0.0)) == (1.0, -1.0, 0.0)


STATES = [PlantState(0.036, 0.0, 0.124, 0.0), PlantState(-0.1, 0.2, -0.03, 0.5),
          PlantState(0.0, 0.0, 0.0, 0.0)]


@pytest.mark.parametrize('state', STATES)
def test_laws_by_hand(state: PlantState) -> None:
    c = Config()
    dt = c.dt_s
    ilqr = IntegralLqr(c.model, c.controller, dt)
    smc = IntegralSlidingMode(c.model, c.controller, dt)
    cmd_l, cmd_s = ilqr.step(state), smc.step(state)
    xg = np.array([*state, state[0] * dt])  # integral after one sample
    k = ilqr.design.k
    assert cmd_l.acceleration_m_s2 == pytest.approx(-float(k @ xg), abs=1e-12)  # eq. (21)
    d = smc.design
    s = float(d.c @ xg)
    expected = -(float(d.c @ d.lqr.a_g @ xg) + 1.0 * abs(s) ** 0.7 * np.sign(s)) / d.c_b
    assert cmd_s.sliding_variable == pytest.approx(s, abs=1e-12)
    assert cmd_s.acceleration_m_s2 == pytest.approx(expected, abs=1e-12)  # eq. (17)


@pytest.mark.parametrize('kind', ['ilqr', 'smc'])
def test_bumpless_alignment(kind: str) -> None:
    c = Config()
    ctrl = make_controller(kind, c.model, c.controller, c.dt_s)
    state = STATES[1]
    for target in (-3.0, 0.0, 2.5):
        ctrl.align_integral(state, target)
        assert ctrl.output(state, ctrl.integral_m_s) == pytest.approx(target, abs=1e-9)


def test_controller_rejects_bad_input() -> None:
    c = Config()
    with pytest.raises(ConfigError, match='controller_type'):
        make_controller('pid', c.model, c.controller, c.dt_s)
    with pytest.raises(ConfigError, match='dt'):
        IntegralLqr(c.model, c.controller, 0.0)
    ctrl = IntegralSlidingMode(c.model, ControllerConfig(), c.dt_s)
    with pytest.raises(MessageError, match='not finite'):
        ctrl.step(PlantState(0.0, math.nan, 0.0, 0.0))
    assert ctrl.integral_m_s == 0.0  # a rejected sample leaves the state alone


# Gain design: rejections, the stability margin, the log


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


# Control laws: rejected inputs, the reported integral and surface, transfers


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
