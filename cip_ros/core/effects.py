"""What a rig adds to the model: the physics of the plant effects (``effects.*``).

Pure functions, shared by the simulated plant (:class:`cip_ros.core.plant.CartPendulumPlant`)
and anything that needs the same arithmetic:

- :func:`with_tip_mass`: the nuts on the tip as a point mass at 2 L from the pivot, folded into
  an equivalent rigid pendulum (mass, centre of mass and inertia change together);
- :func:`pendulum_coast`: the pendulum row of the model over part of a sample, with the cart
  accelerating as ``u0 exp(-t / tau)`` (a lagged drive) and Coulomb friction at the pivot,
  sticking when gravity and the cart pull less than the friction holds;
- :func:`lag_motion`: the cart behind the motor through a first-order lag (belt compliance);
- :class:`DriveForce`: the force the drive must put on the cart, m_c a plus the pendulum's
  reaction at the pivot, and the acceleration a force limit allows (lost steps).

Angles are from upright, positive towards +x; accelerations of the pendulum are divided by
the pivot inertia J, as in :class:`cip_ros.core.model.PendulumCoefficients`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

from cip_ros.core.config import PhysicalParameters
from cip_ros.core.model import PendulumCoefficients

TIP_DISTANCE_HALF_LENGTHS = 2.0
"""The tip mass sits at 2 L from the pivot: the end of a pendulum of half-length L."""
MAX_FRICTION_SEGMENTS = 4
"""Reversals of the pendulum's rotation handled within one integration interval."""
REVERSAL_ITERATIONS = 4
"""Regula-falsi iterations that locate the instant the pendulum's rate reaches zero."""


def with_tip_mass(params: PhysicalParameters, tip_mass_kg: float) -> PhysicalParameters:
    """The pendulum with a point mass ``tip_mass_kg`` at 2 L from the pivot (kg).

    The compound pendulum: mass m = m_p + m_t, centre of mass l = (m_p L + 2 m_t L) / m from
    the pivot, pivot inertia J = I + m_p L^2 + m_t (2 L)^2, so the inertia about the new
    centre of mass is J - m l^2. ``tip_mass_kg`` = 0 returns ``params`` itself.
    """
    if tip_mass_kg == 0.0:
        return params
    m_p, half = params.pendulum_mass_kg, params.half_length_m
    tip_m = TIP_DISTANCE_HALF_LENGTHS * half
    mass = m_p + tip_mass_kg
    centre = (m_p * half + tip_mass_kg * tip_m) / mass
    pivot_inertia = params.inertia_kg_m2 + m_p * half**2 + tip_mass_kg * tip_m**2
    return dataclasses.replace(params, pendulum_mass_kg=mass, half_length_m=centre,
                               inertia_kg_m2=pivot_inertia - mass * centre**2)


def _rk4_forced(theta: float, rate: float, h: float, u0: float, u_mid: float, u_end: float,
                c: PendulumCoefficients, friction: float) -> tuple[float, float]:
    """One RK4 step of theta'' = g sin - b u(t) cos - d theta' + friction (rad/s^2 constant)."""
    g, b, d = c.gravity_1_s2, c.input_1_m, c.damping_1_s
    h2 = 0.5 * h
    a1 = g * math.sin(theta) - b * u0 * math.cos(theta) - d * rate + friction
    r2 = rate + h2 * a1
    t2 = theta + h2 * rate
    a2 = g * math.sin(t2) - b * u_mid * math.cos(t2) - d * r2 + friction
    r3 = rate + h2 * a2
    t3 = theta + h2 * r2
    a3 = g * math.sin(t3) - b * u_mid * math.cos(t3) - d * r3 + friction
    r4 = rate + h * a3
    t4 = theta + h * r3
    a4 = g * math.sin(t4) - b * u_end * math.cos(t4) - d * r4 + friction
    h6 = h / 6.0
    return (theta + h6 * (rate + 2.0 * r2 + 2.0 * r3 + r4),
            rate + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4))


def _forced_step(theta: float, rate: float, t0: float, h: float, u0: float, inv_tau: float,
                 c: PendulumCoefficients, friction: float) -> tuple[float, float]:
    """RK4 over [t0, t0 + h] of a sample whose cart acceleration is u0 exp(-t inv_tau)."""
    if inv_tau == 0.0:
        return _rk4_forced(theta, rate, h, u0, u0, u0, c, friction)
    return _rk4_forced(theta, rate, h, u0 * math.exp(-t0 * inv_tau),
                       u0 * math.exp(-(t0 + 0.5 * h) * inv_tau),
                       u0 * math.exp(-(t0 + h) * inv_tau), c, friction)


def pendulum_coast(theta: float, rate: float, h: float, c: PendulumCoefficients,
                   friction_1_s2: float, u0: float = 0.0, inv_tau: float = 0.0,
                   decays: tuple[float, float] | None = None) -> tuple[float, float]:
    """The pendulum over ``h`` seconds: cart acceleration u0 exp(-t inv_tau), pivot friction.

    Parameters
    ----------
    theta, rate : float
        Angle (rad) and rate (rad/s) at the start.
    h : float
        Interval (s), at most one sample.
    c : PendulumCoefficients
        The plant's coefficients.
    friction_1_s2 : float
        Coulomb friction torque over the pivot inertia, tau_c / J (rad/s^2, >= 0).
    u0, inv_tau : float
        Cart acceleration at the start (m/s^2) and its decay rate (1/s); 0, 0: coasting.
    decays : (float, float), optional
        exp(-h inv_tau / 2) and exp(-h inv_tau), when the caller has them.

    Coulomb friction is -tau_c sgn(theta') while the pendulum turns. An interval in which the
    rate changes sign is split where it reaches zero (located by regula falsi on RK4 steps);
    there, and whenever the pendulum is at rest, it stays at rest for the rest of the
    interval if gravity and the cart pull less than the friction holds (|theta''| without
    friction <= tau_c / J), else it starts to turn the way they pull.
    """
    if rate != 0.0:
        direction = 1.0 if rate > 0.0 else -1.0
        half, full = decays if decays is not None else (
            math.exp(-0.5 * h * inv_tau), math.exp(-h * inv_tau))
        end = _rk4_forced(theta, rate, h, u0, u0 * half, u0 * full, c,
                          -friction_1_s2 * direction)
        if end[1] * direction >= 0.0:
            return end
    t = 0.0
    for _ in range(MAX_FRICTION_SEGMENTS):
        remaining = h - t
        if remaining <= 0.0:
            break
        if rate == 0.0:
            u = u0 * math.exp(-t * inv_tau) if inv_tau else u0
            pull = c.gravity_1_s2 * math.sin(theta) - c.input_1_m * u * math.cos(theta)
            if abs(pull) <= friction_1_s2:
                return theta, 0.0
            direction = 1.0 if pull > 0.0 else -1.0
        else:
            direction = 1.0 if rate > 0.0 else -1.0
        friction = -friction_1_s2 * direction
        end = _forced_step(theta, rate, t, remaining, u0, inv_tau, c, friction)
        if end[1] * direction >= 0.0:
            return end
        theta, t = _reversal(theta, rate, t, remaining, end[1], u0, inv_tau, c, friction,
                             direction)
        rate = 0.0
    return theta, rate


def _reversal(theta: float, rate: float, t0: float, h: float, end_rate: float, u0: float,
              inv_tau: float, c: PendulumCoefficients, friction: float,
              direction: float) -> tuple[float, float]:
    """(angle, time) at which the rate, turning in ``direction``, reaches zero in [t0, t0 + h].

    ``end_rate`` at t0 + h has the opposite sign. Regula falsi on the RK4 step from t0 while
    the bracket's start turns in ``direction``; bisection while it is still at rest.
    """
    lo, r_lo, hi, r_hi = 0.0, rate, h, end_rate
    at, angle = lo, theta
    for _ in range(REVERSAL_ITERATIONS):
        if r_lo * direction > 0.0:
            at = lo + (hi - lo) * r_lo / (r_lo - r_hi)
        else:
            at = 0.5 * (lo + hi)
        angle, r = _forced_step(theta, rate, t0, at, u0, inv_tau, c, friction)
        if r * direction > 0.0:
            lo, r_lo = at, r
        else:
            hi, r_hi = at, r
    return angle, t0 + at


class LagState(NamedTuple):
    """Cart position (m) and velocity (m/s) at the end of a sample behind a lagged drive."""

    cart_position_m: float
    cart_velocity_m_s: float
    start_acceleration_m_s2: float
    """The cart's acceleration at the start of the sample (it decays as exp(-t / tau))."""


def lag_motion(cart_m: float, motor_m: float, motor_velocity_m_s: float, tau_s: float,
               h: float, decay: float | None = None) -> LagState:
    """The cart behind a motor moving at constant velocity through a first-order lag.

    x_c' = (x_m - x_c) / tau with x_m(t) = motor_m + v t. With e = x_c - x_m + tau v,
    e' = -e / tau, so x_c(t) = x_m(t) - tau v + e0 exp(-t / tau), the cart's velocity is
    v - (e0 / tau) exp(-t / tau) (continuous across samples: no impulse) and its
    acceleration (e0 / tau^2) exp(-t / tau). ``decay``: exp(-h / tau), when the caller has it.
    """
    e0 = cart_m - motor_m + tau_s * motor_velocity_m_s
    e1 = e0 * (math.exp(-h / tau_s) if decay is None else decay)
    return LagState(motor_m + motor_velocity_m_s * h - tau_s * motor_velocity_m_s + e1,
                    motor_velocity_m_s - e1 / tau_s, e0 / (tau_s * tau_s))


class DriveForce:
    """The horizontal force the drive puts on the cart, and the acceleration a limit allows.

    F = m_c a + H, with H = m (a + l theta'' cos(theta) - l theta'^2 sin(theta)) the force
    the pivot passes to the pendulum (mass m, centre of mass at l). theta'' depends on a
    (the model's pendulum row plus friction), so F = A a + B with
    A = m_c + m - m l (m l / J) cos^2(theta) > m_c.

    Parameters
    ----------
    params : PhysicalParameters
        The plant's pendulum, tip mass folded in (:func:`with_tip_mass`).
    friction_1_s2 : float
        Coulomb friction over the pivot inertia (rad/s^2).
    """

    def __init__(self, params: PhysicalParameters, friction_1_s2: float) -> None:
        self.coeffs = PendulumCoefficients.from_physical(params)
        self.cart_mass_kg = params.cart_mass_kg
        self.mass_kg = params.pendulum_mass_kg
        self.moment_kg_m = params.pendulum_mass_kg * params.half_length_m
        self.friction_1_s2 = friction_1_s2

    def terms(self, theta: float, rate: float) -> tuple[float, float]:
        """(A, B) of F = A a + B at the pendulum state (kg, N)."""
        c, ml = self.coeffs, self.moment_kg_m
        cos, sin = math.cos(theta), math.sin(theta)
        friction = -self.friction_1_s2 * (1.0 if rate > 0.0 else -1.0 if rate < 0.0 else 0.0)
        free = c.gravity_1_s2 * sin - c.damping_1_s * rate + friction
        return (self.cart_mass_kg + self.mass_kg - ml * c.input_1_m * cos * cos,
                ml * (cos * free - rate * rate * sin))

    def force_n(self, acceleration_m_s2: float, theta: float, rate: float) -> float:
        """F (N) for a cart acceleration (m/s^2) at the pendulum state."""
        a_term, b_term = self.terms(theta, rate)
        return a_term * acceleration_m_s2 + b_term

    def limited(self, acceleration_m_s2: float, theta: float, rate: float,
                limit_n: float) -> float:
        """The acceleration itself if |F| <= ``limit_n``, else the one that gives |F| = limit."""
        a_term, b_term = self.terms(theta, rate)
        force = a_term * acceleration_m_s2 + b_term
        if abs(force) <= limit_n:
            return acceleration_m_s2
        return (math.copysign(limit_n, force) - b_term) / a_term
