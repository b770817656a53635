"""Offline closed loop at the sample rate, built from the same objects the nodes use.

plant -> encoders -> estimator -> controller -> stepper -> plant.

It is the reference the node graph is checked against, so the order of operations in
one sample is fixed and documented here (``run_closed_loop``). Two implementations of that
sample exist: ``run_stepwise`` calls the stage objects one after another, as the nodes do;
``run_closed_loop`` does the same arithmetic, in the same order, in one function with the
stages' coefficients in local variables. It is the unit of work of sweeps and calibration;
the tests compare the two sample by sample, to the last bit, with and without plant effects.
"""

from __future__ import annotations

import array
from dataclasses import dataclass
import logging
import math

import numpy as np
from numpy.typing import NDArray

from cip_ros.core.config import Config, from_flat
from cip_ros.core.controllers import IntegralLqr, IntegralSlidingMode, make_controller
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.estimation import DifferenceEstimator, KalmanEstimator, make_estimator
from cip_ros.core.metrics import compute_metrics, Metrics
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import JointPositions, PlantState
from cip_ros.core.scenarios import Scenario
from cip_ros.core.sensors import Encoders
from cip_ros.core.stepper import StepperDriver

_LOG = logging.getLogger(__name__)

SENSOR_MODES = ('encoders', 'ideal')
FALL_THRESHOLD_RAD = 0.8
"""|theta| beyond which the offline run counts as fallen and stops (rad)."""
COLUMNS = 18
"""Values recorded per sample: t, true state (4), estimate (4), u, applied, rate, d_m, s,
the two limit flags, measured x and theta."""


@dataclass(frozen=True)
class Trajectory:
    """Sampled signals of one run; every array has one entry per sample.

    Attributes
    ----------
    time_s : (N,)
    true_state : (N, 4)
        [x (m), x_dot (m/s), theta (rad), theta_dot (rad/s)] of the plant.
    estimate : (N, 4)
        What the controller saw (equals ``true_state`` with ideal sensors).
    command_m_s2 : (N,)
        Controller output u (the signal of eq. 24).
    applied_m_s2 : (N,)
        Acceleration after the stepper's limits.
    step_rate_hz : (N,)
    disturbance_m_s2 : (N,)
        d_m at the sample.
    sliding_variable : (N,)
        s of eq. (8); NaN for ILQR.
    accel_limited, rate_limited : (N,) bool
        Samples where the stepper clipped the command.
    fell_at_s : float or None
        When |theta| first exceeded FALL_THRESHOLD_RAD (the run stops there).
    measured : (N, 2)
        [x (m), theta (rad)] as the encoders read them (the true ones with ideal sensors):
        what a rig records, and what the paper's indices are computed from.
    """

    scenario: str
    controller_type: str
    sensors: str
    alpha: float
    time_s: NDArray[np.float64]
    true_state: NDArray[np.float64]
    estimate: NDArray[np.float64]
    command_m_s2: NDArray[np.float64]
    applied_m_s2: NDArray[np.float64]
    step_rate_hz: NDArray[np.float64]
    disturbance_m_s2: NDArray[np.float64]
    sliding_variable: NDArray[np.float64]
    accel_limited: NDArray[np.bool_]
    rate_limited: NDArray[np.bool_]
    fell_at_s: float | None
    measured: NDArray[np.float64]

    def metrics(self, start_s: float | None = None, end_s: float | None = None) -> Metrics:
        """Indices of eqs. (22)-(24) over a window of this run, on the true state."""
        return compute_metrics(self.time_s, self.true_state[:, 0], self.true_state[:, 2],
                               self.command_m_s2, start_s=start_s, end_s=end_s)

    def measured_metrics(self, start_s: float | None = None,
                         end_s: float | None = None) -> Metrics:
        """Indices of eqs. (22)-(24) on the encoder readings, as a rig computes them."""
        return compute_metrics(self.time_s, self.measured[:, 0], self.measured[:, 1],
                               self.command_m_s2, start_s=start_s, end_s=end_s)


class LoopStages:
    """The five stages of one sample, as the node graph runs them."""

    def __init__(self, config: Config, scenario: Scenario, sensors: str = 'encoders') -> None:
        if sensors not in SENSOR_MODES:
            raise ConfigError(f'sensors = {sensors!r} is not one of {", ".join(SENSOR_MODES)}')
        dt = config.dt_s
        self.config = config
        self.sensors = sensors
        self.plant = CartPendulumPlant(config.plant, config.stepper, dt,
                                       scenario.initial_state, config.effects)
        self.disturbance = scenario.disturbance
        self.encoders = Encoders(config.encoder, config.effects, dt)
        self.estimator: KalmanEstimator | DifferenceEstimator = make_estimator(
            config.model, config.estimator, config.encoder, dt)
        self.controller: IntegralLqr | IntegralSlidingMode = make_controller(
            config.controller.controller_type, config.model, config.controller, dt)
        self.stepper = StepperDriver(config.stepper, dt)
        self.applied_m_s2 = 0.0


def _samples(config: Config, scenario: Scenario, duration_s: float | None) -> int:
    duration = scenario.duration_s if duration_s is None else duration_s
    return int(round(duration * config.sample_rate_hz)) + 1


def _trajectory(config: Config, scenario: Scenario, sensors: str, data: NDArray[np.float64],
                fell_at: float | None) -> Trajectory:
    tuning = config.controller
    return Trajectory(scenario.name, tuning.controller_type, sensors, tuning.alpha,
                      data[:, 0], data[:, 1:5], data[:, 5:9], data[:, 9], data[:, 10],
                      data[:, 11], data[:, 12], data[:, 13], data[:, 14] != 0.0,
                      data[:, 15] != 0.0, fell_at, data[:, 16:18])


def _fell(t: float, theta: float) -> float:
    _LOG.warning('pendulum fell at t = %.3f s (|theta| = %.3f rad)', t, abs(theta))
    return t


def run_stepwise(config: Config, scenario: Scenario, *, sensors: str = 'encoders',
                 duration_s: float | None = None) -> Trajectory:
    """``run_closed_loop`` by the stage objects, one call each, as the node graph runs them.

    The reference the fused loop of ``run_closed_loop`` is tested against.
    """
    stages = LoopStages(config, scenario, sensors)
    n = _samples(config, scenario, duration_s)
    plant, encoders, estimator = stages.plant, stages.encoders, stages.estimator
    controller, stepper, disturbance = stages.controller, stages.stepper, stages.disturbance
    ideal = sensors == 'ideal'
    data = array.array('d')
    applied = 0.0
    fell_at: float | None = None
    for _ in range(n):
        true = plant.state
        if ideal:
            est, seen = true, (true[0], true[2])
        else:
            seen = encoders.to_positions(encoders.read(true))
            est = estimator.update(seen, applied)
        cmd = controller.step(est)
        t = plant.time_s
        d = disturbance(t)
        out = stepper.command(cmd.acceleration_m_s2, d)
        data.extend((t, *true, *est, cmd.acceleration_m_s2, out.applied_acceleration_m_s2,
                     out.step_rate_hz, d, cmd.sliding_variable, out.acceleration_limited,
                     out.rate_limited, *seen))
        if abs(true[2]) > FALL_THRESHOLD_RAD:
            fell_at = _fell(t, true[2])
            break
        plant.advance(out.step_rate_hz, out.total_microsteps)
        applied = out.applied_acceleration_m_s2
    return _trajectory(config, scenario, sensors,
                       np.frombuffer(data, dtype=float).reshape(-1, COLUMNS), fell_at)


def run_closed_loop(config: Config, scenario: Scenario, *, sensors: str = 'encoders',
                    duration_s: float | None = None) -> Trajectory:
    """Run ``scenario`` with the controller named in ``config``.

    One sample k, at t = k dt:
    1. the encoders read the plant (``sensors='ideal'``: the true state is used);
    2. the estimator fuses the positions with the acceleration applied at k-1;
    3. the controller integrates x and computes u_k;
    4. the stepper driver adds d_m(t_k) and turns the sum into a step rate and a
       microstep total;
    5. the plant advances to k+1 under those pulses.

    The same floats as ``run_stepwise``, about twice as fast: see ``_fused_loop``.
    """
    stages = LoopStages(config, scenario, sensors)
    data, fell_at = _fused_loop(stages, _samples(config, scenario, duration_s))
    return _trajectory(config, scenario, sensors,
                       np.frombuffer(data, dtype=float).reshape(-1, COLUMNS), fell_at)


def _not_finite(what: str, values: tuple[float, ...]) -> MessageError:
    return MessageError(f'{what} {values if len(values) > 1 else values[0]!r} is not finite')


def _fused_loop(stages: LoopStages, n: int) -> tuple[array.array[float], float | None]:
    """The samples of ``run_closed_loop``: every stage's arithmetic written out in one loop.

    Long because it is the point: the coefficients of the plant, encoders, Kalman filter,
    controller and stepper driver sit in local variables and each stage's expressions are
    copied here term by term, in the objects' order, so the floats are theirs to the last
    bit without a call, an attribute look-up or a NamedTuple per stage and sample. Stages
    with no written-out form (plant effects that change a sample's motion, noisy encoders,
    the difference estimator) are called as objects.
    """
    plant, encoders, estimator = stages.plant, stages.encoders, stages.estimator
    controller, stepper = stages.controller, stages.stepper
    disturbance = stages.disturbance
    has_disturbance = bool(disturbance.segments)
    ideal = stages.sensors == 'ideal'
    plain_plant, plain_encoders = plant.plain, encoders.plain
    g_term, input_term, damping_term = plant.coeffs
    dt = plant.dt_s
    h2, h6 = 0.5 * dt, dt / 6.0
    m_step, home = plant.m_per_microstep, plant.home_m
    _, v_plant, theta, omega = plant.state
    total = plant.total_microsteps
    cpm, cprad = encoders.cart_counts_per_m, encoders.pendulum_counts_per_rad
    cart_zero, cart_sign, pendulum_zero, pendulum_sign = encoders.calibration
    read, update = encoders.read, estimator.update
    kalman = isinstance(estimator, KalmanEstimator)
    if isinstance(estimator, KalmanEstimator):
        design = estimator.design
        (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), \
            (a30, a31, a32, a33) = [tuple(float(v) for v in row) for row in design.a_d]
        b0, b1, b2, b3 = (float(v) for v in design.b_d[:, 0])
        (m00, m01), (m10, m11), (m20, m21), (m30, m31) = [
            tuple(float(v) for v in row) for row in design.filter_gain]
    first = True
    x0 = x1 = x2 = x3 = 0.0
    ilqr = isinstance(controller, IntegralLqr)
    if isinstance(controller, IntegralLqr):
        gains = controller.design.k
    else:
        surface = controller.design
        gains = surface.c
        ca0, ca1, ca2, ca3 = (float(v) for v in surface.c_a[:4])
        inv_cb, k_sw, alpha = 1.0 / surface.c_b, controller.k_sw, controller.alpha
    k0, k1, k2, k3, k4 = (float(v) for v in gains)
    dt_c, integral = controller.dt_s, controller.integral_m_s
    a_max, v_max = stepper.config.max_acceleration_m_s2, stepper.config.max_velocity_m_s
    steps_per_m, dt_s = stepper.config.microsteps_per_m, stepper.dt_s
    v_cmd, exact = stepper.velocity_m_s, 0.0
    pi, two_pi, floor, cos, sin = math.pi, 2.0 * math.pi, math.floor, math.cos, math.sin
    isfinite, remainder, nan = math.isfinite, math.remainder, math.nan
    data: array.array[float] = array.array('d')
    record = data.extend
    applied = 0.0
    for k in range(n):
        if plain_plant:
            x, v, th, om = home + total * m_step, v_plant, theta, omega
        else:
            x, v, th, om = plant.state
        if ideal:
            e0, e1, e2, e3 = x, v, th, om
            seen_x, seen_th = x, th
        else:
            if plain_encoders:
                cart, pend = floor(x * cpm + 0.5), floor(th * cprad + 0.5)
            else:
                cart, pend = read(PlantState(x, v, th, om))
            seen_th = (pend - pendulum_zero) / cprad
            seen_th *= pendulum_sign
            if not -pi <= seen_th < pi:
                seen_th = remainder(seen_th, two_pi)
            seen_x = (cart - cart_zero) / cpm * cart_sign
            if not kalman:
                e0, e1, e2, e3 = update(JointPositions(seen_x, seen_th), applied)
            elif not isfinite(seen_x + seen_th + applied):
                raise _not_finite('estimator input', (seen_x, seen_th, applied))
            elif first:
                first = False
                x0, x1, x2, x3 = e0, e1, e2, e3 = seen_x, 0.0, seen_th, 0.0
            else:
                p0 = a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + b0 * applied
                p1 = a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 + b1 * applied
                p2 = a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 + b2 * applied
                p3 = a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3 + b3 * applied
                r0, r1 = seen_x - p0, seen_th - p2
                if not -pi <= r1 < pi:  # the shorter way round, as KalmanEstimator
                    r1 = remainder(r1, two_pi)
                x0 = e0 = p0 + m00 * r0 + m01 * r1
                x1 = e1 = p1 + m10 * r0 + m11 * r1
                x2 = e2 = p2 + m20 * r0 + m21 * r1
                if not -pi <= x2 < pi:
                    x2 = e2 = remainder(x2, two_pi)
                x3 = e3 = p3 + m30 * r0 + m31 * r1
        if not isfinite(e0 + e1 + e2 + e3):
            raise _not_finite('state estimate', (e0, e1, e2, e3))
        integral += e0 * dt_c
        if ilqr:
            u = -(k0 * e0 + k1 * e1 + k2 * e2 + k3 * e3 + k4 * integral)
            s = nan
        else:
            s = k0 * e0 + k1 * e1 + k2 * e2 + k3 * e3 + k4 * integral
            equivalent = ca0 * e0 + ca1 * e1 + ca2 * e2 + ca3 * e3
            reaching = k_sw * abs(s) ** alpha * (1.0 if s > 0.0 else -1.0 if s < 0.0 else 0.0)
            u = -inv_cb * (equivalent + reaching)
        t = k * dt
        d = disturbance(t) if has_disturbance else 0.0
        if not isfinite(u):
            raise MessageError(f'commanded acceleration {u!r} m/s^2 is not finite')
        wanted = u + d
        accel = a_max if wanted > a_max else -a_max if wanted < -a_max else wanted
        velocity = v_cmd + accel * dt_s
        limited = v_max if velocity > v_max else -v_max if velocity < -v_max else velocity
        now_applied = (limited - v_cmd) / dt_s
        v_cmd = limited
        rate = limited * steps_per_m
        exact += rate * dt_s
        steps = floor(exact + 0.5)
        record((t, x, v, th, om, e0, e1, e2, e3, u, now_applied, rate, d, s, accel != wanted,
                limited != velocity, seen_x, seen_th))
        if abs(th) > FALL_THRESHOLD_RAD:
            return data, _fell(t, th)
        if plain_plant:
            velocity = rate * m_step
            om -= input_term * cos(th) * (velocity - v_plant)
            v_plant = velocity
            # rk4_pendulum_step with u = 0, pendulum_acceleration written out.
            a1 = g_term * sin(th) - damping_term * om
            r2 = om + h2 * a1
            t2 = th + h2 * om
            a2 = g_term * sin(t2) - damping_term * r2
            r3 = om + h2 * a2
            t3 = th + h2 * r2
            a3 = g_term * sin(t3) - damping_term * r3
            r4 = om + dt * a3
            t4 = th + dt * r3
            a4 = g_term * sin(t4) - damping_term * r4
            theta = th + h6 * (om + 2.0 * r2 + 2.0 * r3 + r4)
            omega = om + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            total = steps
        else:
            plant.advance(rate, steps)
        applied = now_applied
    return data, None
def with_controller(config: Config, controller_type: str | None = None,
                    alpha: float | None = None) -> Config:
    """Config with the controller type and/or alpha replaced (validated)."""
    values: dict[str, object] = {}
    if controller_type is not None:
        values['controller_type'] = controller_type
    if alpha is not None:
        values['alpha'] = alpha
    return from_flat(values, config) if values else config

