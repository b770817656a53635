"""Gain design and control laws against independent results."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from cip_ros.core.config import Config, ControllerConfig, PhysicalParameters
from cip_ros.core.controllers import IntegralLqr, IntegralSlidingMode, make_controller, sgn
from cip_ros.core.design import _check_stabilizable, design_ilqr, design_sliding_surface
from cip_ros.core.errors import ConfigError, DesignError, MessageError
from cip_ros.core.model import augmented_model, nonlinear_system
from cip_ros.core.records import PlantState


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
