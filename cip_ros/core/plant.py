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

The effects of ``effects.*`` (:mod:`cip_ros.core.effects`) make it rig-like: a tip mass
changes the pendulum's coefficients; pivot friction, a lagged drive, lost steps and an
actuation delay change how a sample is advanced. With all of them off the plant runs the
plain arithmetic above, to the last bit.
"""

from __future__ import annotations

from collections import deque
import math

from cip_ros.core.config import PhysicalParameters, PlantEffects, StepperConfig
from cip_ros.core.effects import DriveForce, lag_motion, pendulum_coast, with_tip_mass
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
    effects : PlantEffects, optional
        What the rig adds (default: none). The encoder effects are the encoders' own
        (:class:`cip_ros.core.sensors.Encoders`).

    ``total_microsteps`` is the last total the plant was given (the pulse generator's), so a
    receiver checks commands against it whatever the effects; the cart's position is in
    ``state``.
    """

    def __init__(self, params: PhysicalParameters, stepper: StepperConfig, dt_s: float,
                 initial: PlantState, effects: PlantEffects | None = None) -> None:
        if not dt_s > 0.0:
            raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
        if not all(math.isfinite(v) for v in initial):
            raise ConfigError(f'initial state {tuple(initial)} is not finite')
        effects = effects or PlantEffects()
        self.effects = effects
        self.body = with_tip_mass(params, effects.tip_mass_kg)
        """The true pendulum, tip mass included."""
        self.coeffs = PendulumCoefficients.from_physical(self.body)
        self._input_1_m = self.coeffs.input_1_m
        self.m_per_microstep = 1.0 / stepper.microsteps_per_m
        self.dt_s = dt_s
        self.sample = 0
        self._home_m = initial[0]
        self._stepper_velocity_m_s = initial[1]
        self.total_microsteps = 0
        self._theta = (initial[2], initial[3])
        self._friction_1_s2 = effects.coulomb_friction_n_m / self.body.pivot_inertia_kg_m2
        self._lag_s = effects.drive_lag_s
        self._lag_substeps = max(1, math.ceil(dt_s / effects.drive_lag_s - 1e-9)) \
            if effects.drive_lag_s else 1
        h = dt_s / self._lag_substeps
        self._lag_decays = (math.exp(-0.5 * h / effects.drive_lag_s),
                            math.exp(-h / effects.drive_lag_s)) if effects.drive_lag_s \
            else (1.0, 1.0)
        self._force_limit_n = effects.lost_steps_force_n
        self._drive = DriveForce(self.body, self._friction_1_s2)
        self._pending: deque[tuple[float, int]] = deque(
            [(initial[1] / self.m_per_microstep, 0)] * effects.actuation_delay_samples)
        self.plain = not (self._friction_1_s2 or self._lag_s or self._force_limit_n
                          or effects.actuation_delay_samples)
        """Whether a sample is advanced by the plain arithmetic (no motion effect is on)."""
        self.lost_m = 0.0
        """Cart travel lost to slipping steps so far (m, signed like the steps)."""
        self._cart = (initial[0], initial[1])
        self._motor_m = initial[0]

    @property
    def home_m(self) -> float:
        """Cart position at the start, where the issued microsteps count from (m)."""
        return self._home_m

    @property
    def time_s(self) -> float:
        """Time of the current sample (s)."""
        return self.sample * self.dt_s

    @property
    def state(self) -> PlantState:
        """True state at the current sample."""
        if self.plain:
            return PlantState(self._home_m + self.total_microsteps * self.m_per_microstep,
                              self._stepper_velocity_m_s, *self._theta)
        return PlantState(*self._cart, *self._theta)

    @property
    def applied_step_rate_hz(self) -> float:
        """The step rate the motor ran at over the last sample (after delay and slip)."""
        return self._stepper_velocity_m_s / self.m_per_microstep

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
        if not self.plain:
            self._advance_with_effects(step_rate_hz, int(total_microsteps))
            return
        theta, rate = self._theta
        velocity = step_rate_hz * self.m_per_microstep
        rate -= self._input_1_m * math.cos(theta) * (velocity - self._stepper_velocity_m_s)
        self._stepper_velocity_m_s = velocity
        # The cart coasts within the sample (u = 0): only the pendulum row is integrated.
        self._theta = rk4_pendulum_step(theta, rate, self.dt_s, 0.0, self.coeffs)
        self.total_microsteps = int(total_microsteps)
        self.sample += 1

    def _advance_with_effects(self, step_rate_hz: float, total_microsteps: int) -> None:
        """One sample through the delay, the force limit, the lag and the pivot friction."""
        self.total_microsteps = total_microsteps
        if self._pending:
            self._pending.append((step_rate_hz, total_microsteps))
            step_rate_hz, total_microsteps = self._pending.popleft()
        if self._lag_s:
            self._advance_lagged(total_microsteps)
        else:
            self._advance_rigid(step_rate_hz, total_microsteps)
        self.sample += 1

    def _advance_rigid(self, step_rate_hz: float, total_microsteps: int) -> None:
        """The cart moves with the motor: the rate change is an impulse on the pendulum."""
        theta, rate = self._theta
        dt, previous = self.dt_s, self._stepper_velocity_m_s
        velocity = step_rate_hz * self.m_per_microstep
        if self._force_limit_n:
            wanted = (velocity - previous) / dt
            accel = self._drive.limited(wanted, theta, rate, self._force_limit_n)
            if accel != wanted:
                velocity = previous + accel * dt
                self.lost_m += (step_rate_hz * self.m_per_microstep - velocity) * dt
        rate -= self._input_1_m * math.cos(theta) * (velocity - previous)
        self._stepper_velocity_m_s = velocity
        if self._friction_1_s2:
            self._theta = pendulum_coast(theta, rate, dt, self.coeffs, self._friction_1_s2)
        else:
            self._theta = rk4_pendulum_step(theta, rate, dt, 0.0, self.coeffs)
        self._cart = (self._home_m + total_microsteps * self.m_per_microstep - self.lost_m,
                      velocity)

    def _advance_lagged(self, total_microsteps: int) -> None:
        """The motor runs at the issued microsteps' mean rate; the cart follows through the lag.

        The cart's acceleration is continuous, u0 exp(-t / tau) within the sample, and enters
        the pendulum's integration (sub-steps when tau < dt).
        """
        dt, tau = self.dt_s, self._lag_s
        motor0 = self._motor_m
        velocity = (self._home_m + total_microsteps * self.m_per_microstep - self.lost_m
                    - motor0) / dt
        cart_m, cart_v = self._cart
        theta, rate = self._theta
        if self._force_limit_n:
            wanted = (velocity - cart_v) / tau  # the cart's acceleration at the sample start
            accel = self._drive.limited(wanted, theta, rate, self._force_limit_n)
            if accel != wanted:
                limited = cart_v + accel * tau
                self.lost_m += (velocity - limited) * dt
                velocity = limited
        h, decays = dt / self._lag_substeps, self._lag_decays
        for _ in range(self._lag_substeps):
            lag = lag_motion(cart_m, motor0, velocity, tau, h, decays[1])
            theta, rate = pendulum_coast(theta, rate, h, self.coeffs, self._friction_1_s2,
                                         lag.start_acceleration_m_s2, 1.0 / tau, decays)
            cart_m, cart_v = lag.cart_position_m, lag.cart_velocity_m_s
            motor0 += velocity * h
        self._theta = (theta, rate)
        self._cart = (cart_m, cart_v)
        self._motor_m = motor0
        self._stepper_velocity_m_s = velocity
