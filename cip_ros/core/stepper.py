"""Commanded cart acceleration to stepper pulses: velocity, step rate, whole microsteps."""

from __future__ import annotations

from collections.abc import Callable
import math
from typing import Any

from cip_ros.core.config import StepperConfig
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.health import Health
from cip_ros.core.records import StepperCommand
from cip_ros.core.safety import CommandGate, CommandWatchdog, RailGuard


def ramp_to_stop(velocity_m_s: float, step_m_s: float) -> float:
    """One sample of braking: ``velocity_m_s`` moved towards 0 by ``step_m_s`` (m/s).

    The one stop ramp of the package: the stepper driver's watchdog and rail brake, and
    a pulse generator whose commands stopped, all brake by a_max dt per sample with it.
    """
    if abs(velocity_m_s) <= step_m_s:
        return 0.0
    return velocity_m_s - math.copysign(step_m_s, velocity_m_s)


class StepperDriver:
    """Integrates the commanded acceleration into a step rate within the motor's limits.

    Each sample the acceleration is clipped to +-``max_acceleration_m_s2``, the
    velocity to +-``max_velocity_m_s``, and the step rate is held for the sample.
    Whole microsteps are issued: a phase accumulator carries the fraction, so the
    issued count never drifts more than half a microstep from the integrated rate.
    Every limit that acts is flagged in the returned command.

    The paper's matched disturbance d_m (eq. 7) is added to the commanded
    acceleration here, before the limits: on a stepper rig this is where an
    experiment injects it, since the motor cannot be pushed off its steps.
    """

    def __init__(self, config: StepperConfig, dt_s: float) -> None:
        if not dt_s > 0.0:
            raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
        self.config = config
        self._a_max = config.max_acceleration_m_s2
        self._v_max = config.max_velocity_m_s
        self._microsteps_per_m = config.microsteps_per_m
        self.dt_s = dt_s
        self.velocity_m_s = 0.0
        self._exact_microsteps = 0.0
        self.total_microsteps = 0

    def _issue(self, velocity_m_s: float, accel_limited: bool,
               rate_limited: bool) -> StepperCommand:
        applied = (velocity_m_s - self.velocity_m_s) / self.dt_s
        self.velocity_m_s = velocity_m_s
        rate_hz = velocity_m_s * self._microsteps_per_m
        self._exact_microsteps += rate_hz * self.dt_s
        self.total_microsteps = math.floor(self._exact_microsteps + 0.5)
        return StepperCommand(rate_hz, self.total_microsteps, applied, accel_limited,
                              rate_limited)

    def next_velocity(self, acceleration_m_s2: float) -> float:
        """The velocity ``command(acceleration_m_s2)`` would hold (m/s).

        The acceleration is clipped to its limit, then the velocity to its own.
        """
        a_max, v_max = self._a_max, self._v_max
        accel = a_max if acceleration_m_s2 > a_max else -a_max if acceleration_m_s2 < -a_max \
            else acceleration_m_s2
        velocity = self.velocity_m_s + accel * self.dt_s
        return v_max if velocity > v_max else -v_max if velocity < -v_max else velocity

    def command(self, acceleration_m_s2: float, disturbance_m_s2: float = 0.0) -> StepperCommand:
        """Apply one sample of commanded acceleration plus matched disturbance (m/s^2)."""
        if not math.isfinite(acceleration_m_s2):
            raise MessageError(f'commanded acceleration {acceleration_m_s2!r} m/s^2 is not '
                               f'finite')
        wanted = acceleration_m_s2 + disturbance_m_s2
        a_max = self._a_max
        accel = a_max if wanted > a_max else -a_max if wanted < -a_max else wanted
        v_max = self._v_max
        velocity = self.velocity_m_s + accel * self.dt_s
        limited = v_max if velocity > v_max else -v_max if velocity < -v_max else velocity
        return self._issue(limited, accel != wanted, limited != velocity)

    def stop(self) -> StepperCommand:
        """Ramp towards standstill at the acceleration limit for one sample."""
        return self._issue(ramp_to_stop(self.velocity_m_s, self._a_max * self.dt_s), False,
                           False)


class CartDrive:
    r"""The stepper driver's decisions for one sample, ROS-free.

    A command plus the matched disturbance d_m(t) of the sample becomes pulses within the
    rate and acceleration limits (:class:`StepperDriver`); a command that would carry the
    cart past the rail's soft limit is refused and the cart braked instead
    (:class:`cip_ros.core.safety.RailGuard`). The position it judges by is the driver's own
    (issued microsteps), referenced to the cart encoder at the first sample and again
    whenever the encoder says the cart is elsewhere (:meth:`track`: lost steps).

    When the device stopped the cart on its own, the drive :meth:`hold`\ s: its velocity is
    the device's standstill, and until it follows a command again its position is the
    encoder's at every tracked sample (the cart may still be ramping to rest).
    """

    def __init__(self, config: StepperConfig, dt_s: float, rail: RailGuard,
                 disturbance: Callable[[float], float]) -> None:
        self.driver = StepperDriver(config, dt_s)
        self.rail = rail
        self.disturbance = disturbance
        self._m_per_microstep = 1.0 / config.microsteps_per_m
        self._offset_m = 0.0
        self.referenced = False
        self.holding = False
        self.rereferences = 0
        self.braked_samples = 0
        self.limited_samples = 0

    @property
    def position_m(self) -> float:
        """Cart position from the issued microsteps and the encoder reference (m)."""
        return self._offset_m + self.driver.total_microsteps * self._m_per_microstep

    def reference(self, encoder_position_m: float) -> None:
        """Reference the issued microsteps to the cart encoder's position (m)."""
        self._offset_m = encoder_position_m - self.driver.total_microsteps * \
            self._m_per_microstep
        self.referenced = True

    def track(self, encoder_position_m: float, tolerance_m: float) -> float | None:
        """Reference again when the encoder differs by more than ``tolerance_m``.

        Returns the difference (encoder - issued, m) when it did, else None.
        """
        error = encoder_position_m - self.position_m
        if self.holding:
            self.reference(encoder_position_m)
            return None
        if abs(error) <= tolerance_m:
            return None
        self.reference(encoder_position_m)
        self.rereferences += 1
        return error

    def hold(self) -> None:
        """The device stopped the cart on its own: take its standstill, follow the encoder."""
        self.driver.velocity_m_s = 0.0
        self.holding = True

    def follow(self, acceleration_m_s2: float, t_s: float) -> tuple[StepperCommand, float, bool]:
        """One sample of a command at sample time ``t_s``: (pulses, d_m, braked at the rail)."""
        self.holding = False
        driver = self.driver
        d = self.disturbance(t_s)
        if self.rail.must_brake(self.position_m, driver.next_velocity(acceleration_m_s2 + d)):
            self.braked_samples += 1
            return driver.stop(), d, True
        out = driver.command(acceleration_m_s2, d)
        if out.acceleration_limited or out.rate_limited:
            self.limited_samples += 1
        return out, d, False


def driver_status(gate: CommandGate, drive: CartDrive, watchdog: CommandWatchdog | None,
                  now_ns: int, commanded: bool) -> tuple[Health, str, list[tuple[str, Any]]]:
    """The stepper driver's health: following, ramping or stopped; ERROR while refusing.

    ``watchdog`` is None in lock-step (off: the plant waits for every command);
    ``commanded``: whether any command has been followed yet.
    """
    state = watchdog.state if watchdog is not None else 'off (lockstep)'
    if gate.refusing is not None:
        level, message = Health.ERROR, f'following no command: {gate.refusing}'
    elif state == 'ramping':
        level, message = Health.WARN, 'no command: ramping the cart to a stop'
    elif state == 'stopped':
        level, message = Health.WARN, 'no command: cart stopped'
    elif not commanded:
        level, message = Health.OK, 'waiting for the first command'
    else:
        level, message = Health.OK, 'following commands'
    if level is Health.OK and not drive.referenced and commanded:
        level, message = Health.WARN, f'{message}; position not referenced to the encoder'
    age: Any = watchdog.age_s(now_ns) * 1e3 if watchdog is not None else 'n/a'
    gap_ms: Any = watchdog.window() if watchdog is not None else 'n/a'
    return level, message, [
        ('watchdog', state), ('watchdog_stops', watchdog.stops if watchdog else 0),
        ('command_age_ms', age), ('command_gap_max_ms', gap_ms),
        ('position_m', drive.position_m), ('velocity_m_s', drive.driver.velocity_m_s),
        ('position_referenced', drive.referenced), ('rereferences', drive.rereferences),
        ('controller_armed', gate.controller_armed),
        ('refused_commands', gate.refused), ('rail_brake_samples', drive.braked_samples),
        ('limited_samples', drive.limited_samples), ('dropped_samples', 0)]
