"""Nonlinear cart-pendulum plant moved by the stepper's pulses.

The cart is position-driven: it moves by the microsteps actually issued. Within a
sample the step rate is constant, so the cart velocity is piecewise constant and
each change of rate is an acceleration impulse on the pendulum; its effect,
theta_dot += -(m_p L / J) cos(theta) dv, is applied exactly at the sample
boundary. Between boundaries the pendulum follows ``cart_pendulum_rhs`` under the
matched disturbance d_m(t), integrated with one classical RK4 step per sample
(the pendulum's time constants are ~0.2 s, 200 times the 1 ms step).

The matched disturbance acts as an extra cart acceleration (eq. 7): the cart's
position is the issued microsteps plus the double integral of d_m.
"""

from __future__ import annotations

import math

from cip_ros.core.config import PhysicalParameters, StepperConfig
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.model import cart_pendulum_rhs, PendulumCoefficients
from cip_ros.core.records import PlantState


def rk4_step(t: float, x: tuple[float, float, float, float], h: float,
             u_start: float, u_mid: float, u_end: float,
             coeffs: PendulumCoefficients) -> tuple[float, float, float, float]:
    """One classical Runge-Kutta step of ``cart_pendulum_rhs`` with a time-varying input."""
    f = cart_pendulum_rhs
    k1 = f(t, x, u_start, coeffs)
    h2 = 0.5 * h
    k2 = f(t + h2, (x[0] + h2 * k1[0], x[1] + h2 * k1[1], x[2] + h2 * k1[2],
                    x[3] + h2 * k1[3]), u_mid, coeffs)
    k3 = f(t + h2, (x[0] + h2 * k2[0], x[1] + h2 * k2[1], x[2] + h2 * k2[2],
                    x[3] + h2 * k2[3]), u_mid, coeffs)
    k4 = f(t + h, (x[0] + h * k3[0], x[1] + h * k3[1], x[2] + h * k3[2],
                   x[3] + h * k3[3]), u_end, coeffs)
    h6 = h / 6.0
    return (x[0] + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            x[1] + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
            x[2] + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
            x[3] + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]))


class CartPendulumPlant:
    """The simulated rig: pendulum dynamics and a stepper-driven cart.

    Parameters
    ----------
    params : PhysicalParameters
        The true plant (may differ from the controller's model).
    stepper : StepperConfig
        Microsteps per metre of the belt drive.
    dt_s : float
        Sample time (s).
    initial : PlantState
        State at t = 0.
    """

    def __init__(self, params: PhysicalParameters, stepper: StepperConfig, dt_s: float,
                 initial: PlantState) -> None:
        if not dt_s > 0.0:
            raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
        if not all(math.isfinite(v) for v in initial):
            raise ConfigError(f'initial state {tuple(initial)} is not finite')
        self.coeffs = PendulumCoefficients.from_physical(params)
        self._input_1_m = self.coeffs.input_1_m
        self.m_per_microstep = 1.0 / stepper.microsteps_per_m
        self.dt_s = dt_s
        self.sample = 0
        self._home_m = initial[0]
        self._stepper_velocity_m_s = initial[1]
        self.total_microsteps = 0
        self._theta = (initial[2], initial[3])

    @property
    def time_s(self) -> float:
        """Time of the current sample (s)."""
        return self.sample * self.dt_s

    @property
    def state(self) -> PlantState:
        """True state at the current sample."""
        return PlantState(self._home_m + self.total_microsteps * self.m_per_microstep,
                          self._stepper_velocity_m_s, *self._theta)

    def advance(self, step_rate_hz: float, total_microsteps: int) -> None:
        """Move one sample with the stepper at ``step_rate_hz`` ending at ``total_microsteps``."""
        if not math.isfinite(step_rate_hz):
            raise MessageError(f'step rate {step_rate_hz!r} Hz is not finite')
        theta, rate = self._theta
        velocity = step_rate_hz * self.m_per_microstep
        rate -= self._input_1_m * math.cos(theta) * (velocity - self._stepper_velocity_m_s)
        self._stepper_velocity_m_s = velocity
        # The cart coasts within the sample; only the pendulum half of the state matters.
        x = rk4_step(self.sample * self.dt_s, (0.0, 0.0, theta, rate), self.dt_s, 0.0, 0.0,
                     0.0, self.coeffs)
        self._theta = (x[2], x[3])
        self.total_microsteps = int(total_microsteps)
        self.sample += 1
