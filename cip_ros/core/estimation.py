"""State estimators from quantised encoder positions at the sample rate."""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Protocol

import control
import numpy as np
from numpy.typing import NDArray

from cip_ros.core.config import EncoderConfig, EstimatorConfig, PhysicalParameters
from cip_ros.core.errors import ConfigError, DesignError, MessageError
from cip_ros.core.model import augmented_model
from cip_ros.core.records import JointPositions, PlantState


class Estimator(Protocol):
    """What the loop needs of an estimator."""

    def update(self, measured: JointPositions, acceleration_m_s2: float) -> PlantState:
        """Fuse one sample; ``acceleration_m_s2`` was applied over the previous sample."""

    def reset(self) -> None:
        """Forget the state; the next measurement initialises it."""


@dataclass(frozen=True)
class KalmanDesign:
    """Steady-state discrete Kalman filter on the linearised model.

    The model is the ZOH discretisation of the 4-state part of eqs. (3)-(4) with
    the applied cart acceleration as known input. Process noise: unmodelled cart
    and angular accelerations entering like the input (std from EstimatorConfig).
    Measurement noise: encoder quantisation, variance (1 count)^2 / 12.

    Attributes
    ----------
    a_d, b_d : ndarray (4, 4), (4, 1)
        Discrete model.
    c : ndarray (2, 4)
        Measured outputs x and theta.
    predictor_gain : ndarray (4, 2)
        python-control ``dlqe`` gain L for x[k+1] = A x[k] + B u[k] + L (y[k] - C x[k]).
    filter_gain : ndarray (4, 2)
        M = P C^T (C P C^T + R)^-1, the correction of the current estimate.
    prior_covariance : ndarray (4, 4)
        Steady-state a-priori error covariance P.
    """

    a_d: NDArray[np.float64]
    b_d: NDArray[np.float64]
    c: NDArray[np.float64]
    predictor_gain: NDArray[np.float64]
    filter_gain: NDArray[np.float64]
    prior_covariance: NDArray[np.float64]


def design_kalman(model: PhysicalParameters, tuning: EstimatorConfig,
                  encoder: EncoderConfig, dt_s: float) -> KalmanDesign:
    """Design the steady-state Kalman filter."""
    if not dt_s > 0.0:
        raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
    a_g, b_g = augmented_model(model)
    a, b = a_g[:4, :4], b_g[:4]
    g = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    c = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    sysd = control.c2d(control.ss(a, np.hstack([b, g]), c, 0.0), dt_s, method='zoh')
    a_d = np.asarray(sysd.A)
    b_d = np.asarray(sysd.B[:, :1])
    g_d = np.asarray(sysd.B[:, 1:])
    qn = np.diag([tuning.cart_accel_noise_m_s2**2, tuning.pendulum_accel_noise_rad_s2**2])
    cart_lsb = 1.0 / encoder.cart_counts_per_m
    pendulum_lsb = 2.0 * math.pi / encoder.pendulum_counts_per_rev
    rn = np.diag([cart_lsb**2 / 12.0, pendulum_lsb**2 / 12.0])
    try:
        gain, p, _ = control.dlqe(a_d, g_d, c, qn, rn)
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as err:
        raise DesignError(f'Kalman design failed: {" ".join(str(err).split())}') from err
    p = np.asarray(p)
    m = p @ c.T @ np.linalg.inv(c @ p @ c.T + rn)
    return KalmanDesign(a_d, b_d, c, np.asarray(gain), m, p)


def _angle_difference(a: float, b: float) -> float:
    """The difference a - b the shorter way round, in [-pi, pi] (the angle wraps at +-pi).

    A hanging pendulum whose count flickers across the wrap reads +pi and -pi in turn;
    taken as they come, the filter would average them to an upright 0 rad.
    """
    d = a - b
    return d if -math.pi <= d < math.pi else math.remainder(d, 2.0 * math.pi)


def _wrapped(theta: float) -> float:
    """An angle in [-pi, pi], as the encoder driver reports it."""
    return theta if -math.pi <= theta < math.pi else math.remainder(theta, 2.0 * math.pi)


def _check(measured: JointPositions, acceleration_m_s2: float) -> None:
    if not math.isfinite(measured[0] + measured[1] + acceleration_m_s2):
        raise MessageError(f'estimator input {tuple(measured)}, {acceleration_m_s2!r} '
                           f'is not finite')


class KalmanEstimator:
    """Current-estimate form: predict with the applied acceleration, correct with M."""

    def __init__(self, model: PhysicalParameters, tuning: EstimatorConfig,
                 encoder: EncoderConfig, dt_s: float) -> None:
        self.design = design_kalman(model, tuning, encoder, dt_s)
        self._a = [tuple(float(v) for v in row) for row in self.design.a_d]
        self._b = tuple(float(v) for v in self.design.b_d[:, 0])
        self._m = [tuple(float(v) for v in row) for row in self.design.filter_gain]
        self._x: tuple[float, float, float, float] | None = None

    def reset(self) -> None:
        """Forget the state."""
        self._x = None

    def update(self, measured: JointPositions, acceleration_m_s2: float) -> PlantState:
        """One predict-correct step."""
        _check(measured, acceleration_m_s2)
        x = self._x
        if x is None:
            self._x = (measured[0], 0.0, measured[1], 0.0)
            return PlantState(*self._x)
        a0, a1, a2, a3 = self._a
        b, m, u = self._b, self._m, acceleration_m_s2
        x0, x1, x2, x3 = x
        # Prediction A x + B u, written out: this runs at 1 kHz in pure Python.
        p0 = a0[0] * x0 + a0[1] * x1 + a0[2] * x2 + a0[3] * x3 + b[0] * u
        p1 = a1[0] * x0 + a1[1] * x1 + a1[2] * x2 + a1[3] * x3 + b[1] * u
        p2 = a2[0] * x0 + a2[1] * x1 + a2[2] * x2 + a2[3] * x3 + b[2] * u
        p3 = a3[0] * x0 + a3[1] * x1 + a3[2] * x2 + a3[3] * x3 + b[3] * u
        e0 = measured[0] - p0
        e1 = _angle_difference(measured[1], p2)
        new = (p0 + m[0][0] * e0 + m[0][1] * e1, p1 + m[1][0] * e0 + m[1][1] * e1,
               _wrapped(p2 + m[2][0] * e0 + m[2][1] * e1), p3 + m[3][0] * e0 + m[3][1] * e1)
        self._x = new
        return PlantState(*new)


class DifferenceEstimator:
    """Positions as measured; velocities from first-order low-passed differences."""

    def __init__(self, tuning: EstimatorConfig, dt_s: float) -> None:
        if not dt_s > 0.0:
            raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
        self.dt_s = dt_s
        self.beta = math.exp(-2.0 * math.pi * tuning.difference_cutoff_hz * dt_s)
        self._last: tuple[float, float, float, float] | None = None

    def reset(self) -> None:
        """Forget the state."""
        self._last = None

    def update(self, measured: JointPositions, acceleration_m_s2: float) -> PlantState:
        """Filtered finite differences; the acceleration is not used."""
        _check(measured, acceleration_m_s2)
        last = self._last
        if last is None:
            new = (measured[0], 0.0, measured[1], 0.0)
        else:
            beta, inv_dt = self.beta, 1.0 / self.dt_s
            new = (measured[0],
                   beta * last[1] + (1.0 - beta) * (measured[0] - last[0]) * inv_dt,
                   measured[1],
                   beta * last[3]
                   + (1.0 - beta) * _angle_difference(measured[1], last[2]) * inv_dt)
        self._last = new
        return PlantState(*new)


def make_estimator(model: PhysicalParameters, tuning: EstimatorConfig,
                   encoder: EncoderConfig, dt_s: float) -> KalmanEstimator | DifferenceEstimator:
    """Build the estimator named by ``tuning.estimator_type``."""
    if tuning.estimator_type == 'kalman':
        return KalmanEstimator(model, tuning, encoder, dt_s)
    if tuning.estimator_type == 'difference':
        return DifferenceEstimator(tuning, dt_s)
    raise ConfigError(f'estimator.estimator_type = {tuning.estimator_type!r} is not one of '
                      f'kalman, difference')
