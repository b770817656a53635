"""Cart-pendulum model with the cart acceleration as input (paper, Section II).

``cart_pendulum_rhs`` has python-control's ``updfcn(t, x, u, params)`` signature and
is the single model used by the plant simulation and, through linearisation, by the
controller and estimator design.
"""

from __future__ import annotations

from collections.abc import Sequence
import math
from typing import NamedTuple, TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from cip_ros.core.config import PhysicalParameters

if TYPE_CHECKING:
    import control

STATE_NAMES = ('cart_position_m', 'cart_velocity_m_s', 'pendulum_angle_rad',
               'pendulum_rate_rad_s')
AUGMENTED_STATE_NAMES = (*STATE_NAMES, 'cart_position_integral_m_s')


class PendulumCoefficients(NamedTuple):
    """Coefficients of J theta'' = m_p g L sin(theta) - m_p L a cos(theta) - k_d theta'.

    Each is divided by J = I + m_p L^2.
    """

    gravity_1_s2: float
    """m_p g L / J (1/s^2)."""
    input_1_m: float
    """m_p L / J (1/m)."""
    damping_1_s: float
    """k_d / J (1/s)."""

    @classmethod
    def from_physical(cls, p: PhysicalParameters) -> PendulumCoefficients:
        """Derive the coefficients from physical parameters."""
        j = p.pivot_inertia_kg_m2
        return cls(p.pendulum_mass_kg * p.gravity_m_s2 * p.half_length_m / j,
                   p.pendulum_mass_kg * p.half_length_m / j,
                   p.damping_n_m_s / j)


def cart_pendulum_rhs(t: float, x: Sequence[float], u: float,
                      params: PendulumCoefficients) -> tuple[float, float, float, float]:
    """Nonlinear dynamics dx/dt of the cart-pendulum.

    Parameters
    ----------
    t : float
        Time (s); the dynamics are time-invariant.
    x : sequence of 4 floats
        [x (m), x_dot (m/s), theta (rad, 0 = upright), theta_dot (rad/s)].
    u : float
        Cart acceleration (m/s^2).
    params : PendulumCoefficients
        Model coefficients.
    """
    return (x[1], u, x[3], pendulum_acceleration(x[2], x[3], u, params))


def pendulum_acceleration(theta: float, rate: float, u: float,
                          params: PendulumCoefficients) -> float:
    """Angular acceleration theta'' (rad/s^2) at theta (rad), rate (rad/s) and cart accel u.

    The pendulum row of ``cart_pendulum_rhs``; the plant integrates it on its own
    because the cart's motion is imposed by the stepper.
    """
    return (params.gravity_1_s2 * math.sin(theta) - params.input_1_m * u * math.cos(theta)
            - params.damping_1_s * rate)


def nonlinear_system(params: PhysicalParameters) -> control.NonlinearIOSystem:
    """The model as a python-control nonlinear I/O system (full state output)."""
    import control  # here, not at the top: it takes seconds, and the plant needs none of it

    coeffs = PendulumCoefficients.from_physical(params)

    def updfcn(t: float, x: NDArray[np.float64], u: NDArray[np.float64],
               p: dict[str, object]) -> NDArray[np.float64]:
        dx = cart_pendulum_rhs(t, x.tolist(), float(np.ravel(u)[0]), coeffs)
        return np.array(dx, dtype=float)

    return control.nlsys(updfcn, None, inputs=1, outputs=4, states=4, name='cip')


def augmented_model(params: PhysicalParameters) -> tuple[NDArray[np.float64],
                                                         NDArray[np.float64]]:
    """A_g (5x5) and b_g (5x1) of eqs. (1)-(4), linearised about upright."""
    c = PendulumCoefficients.from_physical(params)
    a_g = np.zeros((5, 5))
    a_g[0, 1] = 1.0
    a_g[2, 3] = 1.0
    a_g[3, 2] = c.gravity_1_s2
    a_g[3, 3] = -c.damping_1_s
    a_g[4, 0] = 1.0
    b_g = np.array([[0.0], [1.0], [0.0], [-c.input_1_m], [0.0]])
    return a_g, b_g


def pendulum_energy_j(x: Sequence[float], params: PhysicalParameters) -> float:
    """Pendulum energy about a fixed pivot, 1/2 J theta_dot^2 + m_p g L cos(theta) (J)."""
    return (0.5 * params.pivot_inertia_kg_m2 * x[3] ** 2
            + params.pendulum_mass_kg * params.gravity_m_s2 * params.half_length_m
            * math.cos(x[2]))
