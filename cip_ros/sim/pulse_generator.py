"""A step-pulse generator with a command timeout, as the rig's would have."""

from __future__ import annotations

import math

from cip_ros.core.errors import ConfigError
from cip_ros.core.safety import TELL_S
from cip_ros.core.stepper import ramp_to_stop


class PulseGenerator:
    """Runs each sample at the newest commanded step rate; stops when commands stop.

    Like a hardware pulse generator it keeps the last rate while no command comes. With a
    command timeout (``timeout_s`` > 0), once ``ceil(timeout_s / dt)`` samples in a row
    went by without a command it ramps the rate to 0 at the acceleration limit, one
    ``a_max dt`` per sample (:func:`cip_ros.core.stepper.ramp_to_stop`). Silence is counted
    in samples, so a pause of the simulation's own process is not taken for the stepper
    driver's silence.

    A ramp disarms it, as the rig's device disarms on its command timeout: it follows
    commands again only once the cart stands, ``TELL_S`` after the ramp began (the loop
    hears of it first), and a command asks for no more than one sample of acceleration
    from rest (:meth:`refusal`), which re-arms it (:meth:`apply` then returns True). A
    cart standing still when the commands stop is not ramped and stays armed (the
    device's idle timeout: nothing to stop).

    Parameters
    ----------
    dt_s : float
        Sample time (s).
    microsteps_per_m : float
        Microsteps per metre of cart travel.
    max_acceleration_m_s2 : float
        Deceleration of the ramp (m/s^2).
    timeout_s : float
        Command timeout (s); 0 keeps the last rate for ever.
    """

    def __init__(self, dt_s: float, microsteps_per_m: float, max_acceleration_m_s2: float,
                 timeout_s: float) -> None:
        if not (dt_s > 0.0 and microsteps_per_m > 0.0 and max_acceleration_m_s2 > 0.0
                and timeout_s >= 0.0):
            raise ConfigError(f'pulse generator: dt = {dt_s!r} s, {microsteps_per_m!r} '
                              f'microsteps/m, a_max = {max_acceleration_m_s2!r} m/s^2 must be '
                              f'> 0 and timeout = {timeout_s!r} s >= 0')
        self.dt_s = dt_s
        self.m_per_microstep = 1.0 / microsteps_per_m
        self.timeout_samples = math.ceil(timeout_s / dt_s - 1e-9) if timeout_s > 0.0 else 0
        self._ramp_m_s = max_acceleration_m_s2 * dt_s
        self.rate_hz = 0.0
        self.total_microsteps = 0
        self.silent_samples = 0
        """Samples in a row without a command."""
        self.ramp_samples = 0
        """Samples ramped down by the timeout, since the start."""
        self.armed = True
        """Whether commands are followed (False from a timeout ramp until a re-arm)."""
        self.rearms = 0
        self.disarmed_samples = 0
        """Samples since the ramp that disarmed it began."""
        self._tell_samples = math.ceil(TELL_S / dt_s - 1e-9)
        self._rest_rate_hz = self._ramp_m_s * microsteps_per_m * (1.0 + 1e-9)

    def refusal(self, rate_hz: float) -> str | None:
        """Why a command of ``rate_hz`` is not followed now (disarmed), or None."""
        if self.armed:
            return None
        if self.rate_hz != 0.0:
            return (f'the pulse generator is ramping the cart to a stop after its command '
                    f'timeout ({abs(self.velocity_m_s):.3f} m/s left)')
        if self.disarmed_samples < self._tell_samples:
            return (f'the pulse generator stopped the cart {self.disarmed_samples} samples '
                    f'ago; the loop is told first (device/armed false)')
        if abs(rate_hz) > self._rest_rate_hz:
            return (f'the pulse generator stopped the cart on its command timeout and is '
                    f'armed again only from rest: the command asks for {abs(rate_hz):.0f} '
                    f'microsteps/s, at most {self._rest_rate_hz:.0f} (one sample of '
                    f'stepper.max_acceleration_m_s2) re-arm it')
        return None

    def apply(self, rate_hz: float, total_microsteps: int) -> bool:
        """Follow a command (:meth:`refusal` None); True when it re-armed the generator.

        ``rate_hz`` holds for this sample; ``total_microsteps`` are issued in all by its end.
        """
        rearmed = not self.armed
        if rearmed:
            self.armed = True
            self.rearms += 1
        self.rate_hz = rate_hz
        self.total_microsteps = total_microsteps
        self.silent_samples = 0
        return rearmed

    def idle(self) -> tuple[str, ...]:
        """A sample without a command: hold the rate, or ramp it down after the timeout.

        Returns the events of this sample: ``'ramp'`` on the first sample of a ramp,
        ``'stopped'`` on the sample that reaches standstill (both, for a slow cart).
        """
        self.silent_samples += 1
        self.disarmed_samples += 1
        events: tuple[str, ...] = ()
        limit = self.timeout_samples
        if limit and self.rate_hz != 0.0 and self.silent_samples >= limit:
            if self.silent_samples == limit:
                events = ('ramp',)
                self.armed = False
                self.disarmed_samples = 0
            speed = ramp_to_stop(abs(self.rate_hz) * self.m_per_microstep, self._ramp_m_s)
            self.rate_hz = math.copysign(speed / self.m_per_microstep, self.rate_hz)
            self.ramp_samples += 1
            if speed == 0.0:
                self.rate_hz = 0.0
                events += ('stopped',)
        self.total_microsteps += int(round(self.rate_hz * self.dt_s))
        return events

    @property
    def velocity_m_s(self) -> float:
        """The cart speed the current rate gives (m/s)."""
        return self.rate_hz * self.m_per_microstep
