"""Offline closed loop at the sample rate, built from the same objects the nodes use.

plant -> encoders -> estimator -> controller -> stepper -> plant.

It is the reference the node graph is checked against, so the order of operations in
one sample is fixed and documented here (``LoopStages.sample``).
"""

from __future__ import annotations

from dataclasses import dataclass
import logging

import numpy as np
from numpy.typing import NDArray

from cip_ros.core.config import Config, from_flat
from cip_ros.core.controllers import IntegralLqr, IntegralSlidingMode, make_controller
from cip_ros.core.errors import ConfigError
from cip_ros.core.estimation import DifferenceEstimator, KalmanEstimator, make_estimator
from cip_ros.core.metrics import compute_metrics, Metrics
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.scenarios import Scenario
from cip_ros.core.sensors import Encoders
from cip_ros.core.stepper import StepperDriver

_LOG = logging.getLogger(__name__)

SENSOR_MODES = ('encoders', 'ideal')
FALL_THRESHOLD_RAD = 0.8
"""|theta| beyond which the offline run counts as fallen and stops (rad)."""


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

    def metrics(self, start_s: float | None = None, end_s: float | None = None) -> Metrics:
        """Indices of eqs. (22)-(24) over a window of this run."""
        return compute_metrics(self.time_s, self.true_state[:, 0], self.true_state[:, 2],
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
                                       scenario.initial_state)
        self.disturbance = scenario.disturbance
        self.encoders = Encoders(config.encoder)
        self.estimator: KalmanEstimator | DifferenceEstimator = make_estimator(
            config.model, config.estimator, config.encoder, dt)
        self.controller: IntegralLqr | IntegralSlidingMode = make_controller(
            config.controller.controller_type, config.model, config.controller, dt)
        self.stepper = StepperDriver(config.stepper, dt)
        self.applied_m_s2 = 0.0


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
    """
    stages = LoopStages(config, scenario, sensors)
    duration = scenario.duration_s if duration_s is None else duration_s
    n = int(round(duration * config.sample_rate_hz)) + 1
    plant, encoders, estimator = stages.plant, stages.encoders, stages.estimator
    controller, stepper, disturbance = stages.controller, stages.stepper, stages.disturbance
    ideal = sensors == 'ideal'
    rows: list[tuple[float, ...]] = []
    append = rows.append
    read, to_positions, update = encoders.read, encoders.to_positions, estimator.update
    applied = 0.0
    fell_at: float | None = None
    for _ in range(n):
        true = plant.state
        if ideal:
            est = true
        else:
            est = update(to_positions(read(true)), applied)
        cmd = controller.step(est)
        t = plant.time_s
        d = disturbance(t)
        out = stepper.command(cmd.acceleration_m_s2, d)
        append((t, *true, *est, cmd.acceleration_m_s2, out.applied_acceleration_m_s2,
                out.step_rate_hz, d, cmd.sliding_variable, out.acceleration_limited,
                out.rate_limited))
        if abs(true[2]) > FALL_THRESHOLD_RAD:
            fell_at = t
            _LOG.warning('pendulum fell at t = %.3f s (|theta| = %.3f rad)', t, abs(true[2]))
            break
        plant.advance(out.step_rate_hz, out.total_microsteps)
        applied = out.applied_acceleration_m_s2
    data = np.array(rows, dtype=float)
    tuning = config.controller
    return Trajectory(scenario.name, tuning.controller_type, sensors, tuning.alpha,
                      data[:, 0], data[:, 1:5], data[:, 5:9], data[:, 9], data[:, 10],
                      data[:, 11], data[:, 12], data[:, 13], data[:, 14] != 0.0,
                      data[:, 15] != 0.0, fell_at)


def with_controller(config: Config, controller_type: str | None = None,
                    alpha: float | None = None) -> Config:
    """Config with the controller type and/or alpha replaced (validated)."""
    values: dict[str, object] = {}
    if controller_type is not None:
        values['controller_type'] = controller_type
    if alpha is not None:
        values['alpha'] = alpha
    return from_flat(values, config) if values else config

