"""An independent implementation of the paper's closed loop, for tests to compare against.

Written from the paper and the documented semantics of one sample (cip_ros.core.runner),
not from the package's code: the gains come from scipy's Riccati solvers instead of
python-control, the model matrices are written out from the physical parameters, the
pendulum is integrated with four classical Runge-Kutta sub-steps per sample (the plant
takes one), the Kalman filter is discretised with scipy's ``expm`` and solved with
``solve_discrete_are``, and the indices are numpy's trapezoid rule.

One sample k at t = k dt: the encoders read the plant (or the true state is used), the
estimator fuses the positions with the acceleration applied at k-1, the controller adds
x dt to the integral and computes u, the stepper adds d_m(t) before its acceleration and
velocity limits and issues whole microsteps, the cart's velocity change kicks the
pendulum (theta_dot -= (m_p L / J) cos(theta) dv) and the pendulum coasts for dt.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any

import numpy as np
from scipy.linalg import expm, solve_continuous_are, solve_discrete_are

# numpy 2 renamed trapz (numpy 1.26, Ubuntu 24.04's, has only the old name).
trapezoid = getattr(np, 'trapezoid', None) or np.trapz


@dataclass(frozen=True)
class Rig:
    """Physical parameters (SI), as in the paper's Section IV and the package defaults."""

    g: float = 9.81
    m_p: float = 0.188
    half_length: float = 0.34
    inertia: float = 0.0072442667  # m_p L^2 / 3 to 8 digits, as config/cip_ros.yaml
    damping: float = 0.001

    @property
    def pivot_inertia(self) -> float:
        return self.inertia + self.m_p * self.half_length**2

    @property
    def gravity_term(self) -> float:
        return self.m_p * self.g * self.half_length / self.pivot_inertia

    @property
    def input_term(self) -> float:
        return self.m_p * self.half_length / self.pivot_inertia

    @property
    def damping_term(self) -> float:
        return self.damping / self.pivot_inertia


def augmented(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """A_g and b_g of eqs. (3)-(4)."""
    a = np.array([[0, 1, 0, 0, 0], [0, 0, 0, 0, 0], [0, 0, 0, 1, 0],
                  [0, 0, rig.gravity_term, -rig.damping_term, 0], [1, 0, 0, 0, 0]], dtype=float)
    b = np.array([[0.0], [1.0], [0.0], [-rig.input_term], [0.0]])
    return a, b


def lqr_gain(rig: Rig, q_diag: tuple[float, ...], r: float) -> np.ndarray:
    """K = R^-1 b^T P with P from scipy's continuous ARE (eqs. 14-15)."""
    a, b = augmented(rig)
    p = solve_continuous_are(a, b, np.diag(q_diag), np.array([[r]]))
    return (b.T @ p / r).ravel()


def sliding_surface(rig: Rig, k: np.ndarray) -> np.ndarray:
    """C = [k 1] [A_g b_g]^+ (eq. 13)."""
    a, b = augmented(rig)
    return np.append(k, 1.0) @ np.linalg.pinv(np.hstack([a, b]))


@dataclass(frozen=True)
class KalmanReference:
    """Steady-state current-estimate Kalman filter of the 4-state model."""

    a_d: np.ndarray
    b_d: np.ndarray
    gain: np.ndarray
    prior_covariance: np.ndarray


def kalman(rig: Rig, dt: float, cart_noise: float = 0.02, pendulum_noise: float = 0.1,
           cart_counts_per_m: float = 80000.0,
           pendulum_counts_per_rev: float = 1024.0) -> KalmanReference:
    """The estimator's documented design, built independently.

    Model: the ZOH discretisation of the 4-state part of eqs. (3)-(4), the applied
    acceleration as known input; process noise: cart and angular accelerations (std
    ``cart_noise`` m/s^2, ``pendulum_noise`` rad/s^2) held over a sample like the input;
    measurement noise: quantisation, variance lsb^2 / 12.
    """
    a, b = augmented(rig)
    a4, b4 = a[:4, :4], b[:4]
    g = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    block = np.zeros((7, 7))
    block[:4, :4] = a4
    block[:4, 4:5] = b4
    block[:4, 5:] = g
    e = expm(block * dt)
    a_d, b_d, g_d = e[:4, :4], e[:4, 4:5], e[:4, 5:]
    q = g_d @ np.diag([cart_noise**2, pendulum_noise**2]) @ g_d.T
    c = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    lsb = np.array([1.0 / cart_counts_per_m, 2 * math.pi / pendulum_counts_per_rev])
    r = np.diag(lsb**2 / 12.0)
    p = solve_discrete_are(a_d.T, c.T, q, r)
    m = p @ c.T @ np.linalg.inv(c @ p @ c.T + r)
    return KalmanReference(a_d, b_d[:, 0], m, p)


def _pendulum_rhs(theta: float, rate: float, rig: Rig) -> float:
    return rig.gravity_term * math.sin(theta) - rig.damping_term * rate


def coast(theta: float, rate: float, dt: float, rig: Rig, substeps: int = 4) -> tuple[float,
                                                                                  float]:
    """The pendulum with the cart at constant velocity for ``dt`` (RK4 sub-steps)."""
    h = dt / substeps
    for _ in range(substeps):
        k1t, k1r = rate, _pendulum_rhs(theta, rate, rig)
        k2t, k2r = rate + 0.5 * h * k1r, _pendulum_rhs(theta + 0.5 * h * k1t,
                                                       rate + 0.5 * h * k1r, rig)
        k3t, k3r = rate + 0.5 * h * k2r, _pendulum_rhs(theta + 0.5 * h * k2t,
                                                       rate + 0.5 * h * k2r, rig)
        k4t, k4r = rate + h * k3r, _pendulum_rhs(theta + h * k3t, rate + h * k3r, rig)
        theta += h / 6 * (k1t + 2 * k2t + 2 * k3t + k4t)
        rate += h / 6 * (k1r + 2 * k2r + 2 * k3r + k4r)
    return theta, rate


@dataclass
class ReferenceRun:
    """Sampled signals of a reference run."""

    t: np.ndarray
    state: np.ndarray
    u: np.ndarray
    applied: np.ndarray

    def indices(self) -> dict[str, float]:
        """IAE_x, IAE_theta, IAC (eqs. 22-24), numpy's trapezoid rule."""
        return {'iae_x': float(trapezoid(np.abs(self.state[:, 0]), self.t)),
                'iae_theta': float(trapezoid(np.abs(self.state[:, 2]), self.t)),
                'iac': float(trapezoid(np.abs(self.u), self.t))}


def disturbance(t: float, segments: list[dict[str, Any]]) -> float:
    """d_m(t) from scenario segments (step or sine of absolute time)."""
    total = 0.0
    for seg in segments:
        if seg['start_s'] <= t < seg['end_s']:
            if seg['kind'] == 'step':
                total += seg['amplitude_m_s2']
            else:
                total += seg['amplitude_m_s2'] * math.sin(
                    seg.get('angular_frequency_rad_s', 0.0) * t + seg.get('phase_rad', 0.0))
    return total


def run(controller: str, duration_s: float, *, sensors: str = 'ideal', alpha: float = 0.7,
        k_sw: float = 1.0, rig: Rig = Rig(), x0: tuple[float, ...] = (0.036, 0.0, 0.124, 0.0),
        disturbance_segments: list[dict[str, Any]] | None = None, dt: float = 0.001,
        q_diag: tuple[float, ...] = (0.01, 0.001, 0.05, 0.002, 0.1), r: float = 1.0,
        a_max: float = 20.0, v_max: float = 1.0, microsteps_per_m: float = 80000.0,
        cart_counts_per_m: float = 80000.0,
        pendulum_counts_per_rev: float = 1024.0) -> ReferenceRun:
    """The closed loop of the paper, sample by sample, for ``duration_s``."""
    k = lqr_gain(rig, q_diag, r)
    _, b = augmented(rig)
    c = sliding_surface(rig, k)
    a, _ = augmented(rig)
    c_a, c_b = c @ a, float(c @ b[:, 0])
    kf = kalman(rig, dt, cart_counts_per_m=cart_counts_per_m,
                pendulum_counts_per_rev=pendulum_counts_per_rev)
    cmat = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    cart_cpm, pend_cpr = cart_counts_per_m, pendulum_counts_per_rev / (2 * math.pi)
    segments = disturbance_segments or []
    home, v, theta, rate = x0
    exact_steps, steps = 0.0, 0
    integral, applied_prev = 0.0, 0.0
    estimate: np.ndarray | None = None
    n = int(round(duration_s / dt)) + 1
    out_t, out_x, out_u, out_a = [], [], [], []
    for i in range(n):
        t = i * dt
        x = home + steps / microsteps_per_m
        true = np.array([x, v, theta, rate])
        if sensors == 'ideal':
            seen = true
        else:
            y = np.array([math.floor(x * cart_cpm + 0.5) / cart_cpm,
                          math.floor(theta * pend_cpr + 0.5) / pend_cpr])
            if estimate is None:
                estimate = np.array([y[0], 0.0, y[1], 0.0])
            else:
                predicted = kf.a_d @ estimate + kf.b_d * applied_prev
                estimate = predicted + kf.gain @ (y - cmat @ predicted)
            seen = estimate
        integral += seen[0] * dt
        xg = np.append(seen, integral)
        if controller == 'ilqr':
            u = -float(k @ xg)
        else:
            s = float(c @ xg)
            u = -(float(c_a[:4] @ seen) + k_sw * abs(s) ** alpha * np.sign(s)) / c_b
        wanted = u + disturbance(t, segments)
        accel = min(max(wanted, -a_max), a_max)
        v_new = min(max(v + accel * dt, -v_max), v_max)
        applied = (v_new - v) / dt
        out_t.append(t)
        out_x.append(true)
        out_u.append(u)
        out_a.append(applied)
        if abs(theta) > 0.8:
            break
        rate -= rig.input_term * math.cos(theta) * (v_new - v)
        v = v_new
        exact_steps += v * microsteps_per_m * dt
        steps = math.floor(exact_steps + 0.5)
        theta, rate = coast(theta, rate, dt, rig)
        applied_prev = applied
    return ReferenceRun(np.array(out_t), np.array(out_x), np.array(out_u), np.array(out_a))
