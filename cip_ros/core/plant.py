"""Nonlinear cart-pendulum plant moved by the stepper's pulses.

The cart is position-driven: it moves by the microsteps actually issued. Within a
sample the step rate is constant, so the cart velocity is piecewise constant and
each change of rate is an acceleration impulse on the pendulum; its effect,
theta_dot += -(m_p L / J) cos(theta) dv, is applied exactly at the sample
boundary. Between boundaries the pendulum follows the pendulum row of
``cart_pendulum_rhs`` with zero cart acceleration, integrated with one classical
RK4 step per sample (the pendulum's time constants are ~0.2 s, 200 times the 1 ms
step).

A stepper cannot be pushed off its steps, so the paper's matched disturbance d_m
(eq. 7) enters at the actuator, added to the commanded acceleration by the
stepper driver (``StepperDriver.command``), not here.
"""

from __future__ import annotations

import math

from cip_ros.core.config import PhysicalParameters, StepperConfig
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.model import pendulum_acceleration, PendulumCoefficients
from cip_ros.core.records import PlantState


def rk4_pendulum_step(theta: float, rate: float, h: float, u: float,
                      coeffs: PendulumCoefficients) -> tuple[float, float]:
    """One classical Runge-Kutta step of the pendulum row of the model, u held constant."""
    f = pendulum_acceleration
    h2 = 0.5 * h
    a1 = f(theta, rate, u, coeffs)
    r2 = rate + h2 * a1
    a2 = f(theta + h2 * rate, r2, u, coeffs)
    r3 = rate + h2 * a2
    a3 = f(theta + h2 * r2, r3, u, coeffs)
    r4 = rate + h * a3
    a4 = f(theta + h * r3, r4, u, coeffs)
    h6 = h / 6.0
    return (theta + h6 * (rate + 2.0 * r2 + 2.0 * r3 + r4),
            rate + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4))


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

    def push(self, rate_change_rad_s: float) -> None:
        """A push on the pendulum: ``rate_change_rad_s`` added to theta_dot now (rad/s)."""
        if not math.isfinite(rate_change_rad_s):
            raise MessageError(f'push {rate_change_rad_s!r} rad/s is not finite')
        theta, rate = self._theta
        self._theta = (theta, rate + rate_change_rad_s)

    def advance(self, step_rate_hz: float, total_microsteps: int) -> None:
        """Move one sample with the stepper at ``step_rate_hz`` ending at ``total_microsteps``."""
        if not math.isfinite(step_rate_hz):
            raise MessageError(f'step rate {step_rate_hz!r} Hz is not finite')
        theta, rate = self._theta
        velocity = step_rate_hz * self.m_per_microstep
        rate -= self._input_1_m * math.cos(theta) * (velocity - self._stepper_velocity_m_s)
        self._stepper_velocity_m_s = velocity
        # The cart coasts within the sample (u = 0): only the pendulum row is integrated.
        self._theta = rk4_pendulum_step(theta, rate, self.dt_s, 0.0, self.coeffs)
        self.total_microsteps = int(total_microsteps)
        self.sample += 1
