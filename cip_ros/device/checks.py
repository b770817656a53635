"""What the rig bridge checks, ROS-free: the device it talks to, each command, the direction.

- :func:`device_limits`: the CONFIG the host sends, its own limits plus 5 % so that the
  device's are a backstop that a healthy loop never meets (docs/device_protocol.md, 7.3).
- :func:`check_identity`: the device ticks at the loop's rate and has the resolutions the
  host is configured for; every mismatch is named with both values.
- :class:`CommandCheck`: a stepper command the cart can follow, as the simulated rig
  checks it (``cip_ros.sim.rig.SimulatedRig.check_command``): a rate within the limit and
  a microstep total reachable at that limit from the previous command's.
- :class:`DirectionCheck`: the calibrated cart position moves the way, and about as far
  as, the steps issued say; a wrong ``encoder.cart_sign`` (or a reversed driver) shows
  within a few millimetres instead of as a cart running away.
- :class:`LostStepsCheck`: the cart follows the device's own steps since the ARM, like
  with like: both latched by the device at the same tick, the position calibrated.
- :class:`RateTracker`: the rate sent keeps the device on the stepper driver's microstep
  totals when commands miss their tick, as the simulated rig follows the totals exactly.
"""

from __future__ import annotations

import math

from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.device.errors import DeviceError
from cip_ros.device.protocol import Configure, EndStopMode, Identity, TICK_US

LIMIT_MARGIN = 1.05
"""The device's rate and acceleration limits are the host's times this (spec 7.3)."""
RATE_TOLERANCE = 1e-9
"""Relative slack on the host's step-rate limit (a rate computed at exactly v_max)."""
RATIO_LOW, RATIO_HIGH = 0.5, 2.0
"""Cart encoder travel over steps travel outside this range is a fault."""
LOST_STEPS_M = 0.002
"""The cart this far from where the device's steps since the ARM put it: steps were lost
(well above a count of quantisation and a belt's give under the acceleration limit)."""
JUMP_SLACK_M = 1e-3
"""A position that moves this much more than the steps allow between two samples was
re-zeroed (a calibration service), not moved."""


def device_limits(config: Config) -> Configure:
    """The CONFIG for ``config``: limits 5 % above the host's, the command timeout, end stops."""
    stepper, rig = config.stepper, config.rig
    max_rate = math.ceil(LIMIT_MARGIN * stepper.max_velocity_m_s * stepper.microsteps_per_m
                         * 1000.0)
    accel = math.ceil(LIMIT_MARGIN * stepper.max_acceleration_m_s2 * stepper.microsteps_per_m)
    mode = EndStopMode.RAMP if rig.end_stop_mode == 'ramp' else EndStopMode.STOP
    return Configure(0, max_rate, accel, accel, round(rig.command_timeout_s * 1e6), int(mode))


def resolution_mismatches(identity: Identity, config: Config
                          ) -> list[tuple[str, int, str, float]]:
    """The resolutions an IDENTITY reports that differ from ``config``'s.

    Each as (IDENTITY field, the device's value, the host's parameter, its value).
    """
    return [(name, device, parameter, host) for name, device, host, parameter in (
        ('cart_counts_per_m', identity.cart_counts_per_m, config.encoder.cart_counts_per_m,
         'encoder.cart_counts_per_m'),
        ('pendulum_counts_per_rev', identity.pendulum_counts_per_rev,
         config.encoder.pendulum_counts_per_rev, 'encoder.pendulum_counts_per_rev'),
        ('steps_per_m', identity.steps_per_m, config.stepper.microsteps_per_m,
         'stepper.microsteps_per_m')) if device != host]


def check_identity(identity: Identity, config: Config, limits: Configure) -> None:
    """Raise DeviceError unless the device fits ``config`` and accepts ``limits``."""
    problems = []
    period_us = 1e6 / config.sample_rate_hz
    if identity.tick_us != TICK_US or identity.tick_us != period_us:
        problems.append(f'it ticks every {identity.tick_us} us; protocol version 1 ticks every '
                        f'{TICK_US} us and sample_rate_hz = {config.sample_rate_hz:g} needs '
                        f'{period_us:g} us')
    for name, device, parameter, host in resolution_mismatches(identity, config):
        problems.append(f'it reports {name} = {device}, but {parameter} = {host:g}')
    for name, wanted, largest, source in (
            ('max_rate_millisteps_s', limits.max_rate_millisteps_s,
             identity.max_rate_millisteps_s, 'stepper.max_velocity_m_s'),
            ('accel_steps_s2', limits.accel_steps_s2, identity.max_accel_steps_s2,
             'stepper.max_acceleration_m_s2')):
        if wanted > largest:
            problems.append(f'CONFIG needs {name} = {wanted} ({LIMIT_MARGIN:g} x {source}); the '
                            f'device accepts at most {largest}')
    timeout = limits.command_timeout_us
    if not identity.min_command_timeout_us <= timeout <= identity.max_command_timeout_us:
        problems.append(f'rig.command_timeout_s = {timeout * 1e-6:g} s is outside the '
                        f"device's {identity.min_command_timeout_us * 1e-6:g} to "
                        f'{identity.max_command_timeout_us * 1e-6:g} s')
    if not identity.end_stop_modes >> limits.end_stop_mode & 1:
        problems.append(f'rig.end_stop_mode = {config.rig.end_stop_mode} is not among the '
                        f'end-stop modes it supports (bit mask {identity.end_stop_modes:#x})')
    if problems:
        raise DeviceError(f'device {identity.firmware_id!r} ({firmware_text(identity)}) does '
                          f'not fit the configuration: ' + '; '.join(problems))


def firmware_text(identity: Identity) -> str:
    """``firmware 0.1.0`` from IDENTITY's ``firmware_version``."""
    v = identity.firmware_version
    return f'firmware {v >> 16}.{v >> 8 & 0xFF}.{v & 0xFF}'


class CommandCheck:
    """Stepper commands the cart can follow: within the rate limit, a reachable total.

    Parameters
    ----------
    max_velocity_m_s, microsteps_per_m : float
        The host's step-rate limit (``stepper.*``).
    dt_s : float
        The device tick (s).
    """

    def __init__(self, max_velocity_m_s: float, microsteps_per_m: float, dt_s: float) -> None:
        self.limit_hz = max_velocity_m_s * microsteps_per_m
        self._max_rate_hz = self.limit_hz * (1.0 + RATE_TOLERANCE)
        self._max_steps_per_tick = self._max_rate_hz * dt_s
        self.last_total: int | None = None
        self.refused = 0

    def restart(self) -> None:
        """Forget the previous command (the device was armed again)."""
        self.last_total = None

    def check(self, rate_hz: float, total_microsteps: int, ticks: int) -> None:
        """Raise MessageError (counted) for a command the cart cannot follow.

        ``ticks``: device ticks between the sample the previous command answered and the
        sample this one answers. A total more than ``ticks`` ticks at the rate limit (plus
        one microstep of rounding) from the previous total cannot be reached.
        """
        try:
            if not abs(rate_hz) <= self._max_rate_hz:
                raise MessageError(f'step rate {rate_hz!r} Hz is beyond the limit '
                                   f'stepper.max_velocity_m_s x stepper.microsteps_per_m = '
                                   f'{self.limit_hz:g} Hz')
            last = self.last_total
            if last is not None:
                reachable = self._max_steps_per_tick * max(ticks, 1) + 1.0
                jump = total_microsteps - last
                if not abs(jump) <= reachable:
                    raise MessageError(f'stepper total {total_microsteps} is {jump} microsteps '
                                       f"from the previous command's {last}; at most "
                                       f'{reachable:.0f} are reachable in {max(ticks, 1)} '
                                       f'tick(s)')
        except MessageError:
            self.refused += 1
            raise
        self.last_total = total_microsteps


class DirectionCheck:
    """Compares the calibrated cart motion with the steps issued, window by window.

    Each window starts at a matched pair (position, steps) and ends once the steps have
    moved ``distance_m``; the cart position must then have moved the same way by 1/2 to
    2 times as much. A position that jumps by more than the steps allow between two
    samples (a calibration service zeroed the cart, a hand moved it) starts a new window.

    Parameters
    ----------
    microsteps_per_m : float
    distance_m : float
        Steps travel of one window (m).
    """

    def __init__(self, microsteps_per_m: float, distance_m: float) -> None:
        self.m_per_step = 1.0 / microsteps_per_m
        self.distance_m = distance_m
        self.windows = 0
        """Windows that passed."""
        self._start: tuple[float, int] | None = None
        self._last: tuple[float, int] | None = None

    def restart(self) -> None:
        """Start again (the outputs were off: the cart may have been moved by hand)."""
        self._start = self._last = None

    def sample(self, position_m: float, steps: int) -> str | None:
        """One matched pair; the reason of a mismatch, once its window ends, else None."""
        last = self._last
        self._last = (position_m, steps)
        if last is not None and abs(position_m - last[0]) > (
                abs(steps - last[1]) * self.m_per_step + JUMP_SLACK_M):
            self._start = None
        if self._start is None:
            self._start = (position_m, steps)
            return None
        x0, s0 = self._start
        by_steps = (steps - s0) * self.m_per_step
        if abs(by_steps) < self.distance_m:
            return None
        moved = position_m - x0
        self._start = (position_m, steps)
        ratio = moved / by_steps
        if ratio < 0.0:
            return (f'the cart position moved {moved * 1e3:+.1f} mm while the steps issued '
                    f'moved it {by_steps * 1e3:+.1f} mm: encoder.cart_sign is wrong, or the '
                    f"stepper driver's direction is reversed")
        if not RATIO_LOW <= ratio <= RATIO_HIGH:
            return (f'the cart position moved {moved * 1e3:+.1f} mm while the steps issued '
                    f'moved it {by_steps * 1e3:+.1f} mm: steps are lost, or '
                    f'stepper.microsteps_per_m or encoder.cart_counts_per_m is wrong')
        self.windows += 1
        return None


class LostStepsCheck:
    """The calibrated cart position against the device's own steps since the ARM.

    Like with like: ``steps_total`` and the cart counts are latched by the device at the
    same tick, and the position is those counts through the calibration (``encoder.*``:
    counts per metre, sign, zero), so each step moves it by 1 / ``microsteps_per_m``.
    The first pair after an ARM fixes the offset between the two; a cart that differs from
    offset + steps by more than ``tolerance_m`` lost steps (or a resolution is wrong). The
    report names the difference, and the offset moves to it, so that the next report is
    of steps lost since. A position that jumps by more than the steps allow between two
    samples was re-zeroed by a calibration service: a new offset, no report. The
    stepper driver's own plan is no part of it: the device runs its own limits, ramps and
    timeouts, and the cart follows what the device issued, not what was planned.

    Parameters
    ----------
    microsteps_per_m : float
    tolerance_m : float
    """

    def __init__(self, microsteps_per_m: float, tolerance_m: float = LOST_STEPS_M) -> None:
        self.m_per_step = 1.0 / microsteps_per_m
        self.tolerance_m = tolerance_m
        self.error_m = 0.0
        """The latest difference, cart - (offset + steps) (m)."""
        self.reports = 0
        self._offset_m: float | None = None
        self._last: tuple[float, int] | None = None

    def restart(self) -> None:
        """The device was armed again (or its outputs were off): the next pair is the offset."""
        self._offset_m = self._last = None
        self.error_m = 0.0

    def sample(self, position_m: float, steps: int) -> str | None:
        """One matched pair (m, device steps); why steps look lost, else None."""
        last = self._last
        self._last = (position_m, steps)
        if last is not None and abs(position_m - last[0]) > (
                abs(steps - last[1]) * self.m_per_step + JUMP_SLACK_M):
            self._offset_m = None
        by_steps = steps * self.m_per_step
        if self._offset_m is None:
            self._offset_m = position_m - by_steps
            self.error_m = 0.0
            return None
        error = position_m - (self._offset_m + by_steps)
        self.error_m = error
        if abs(error) <= self.tolerance_m:
            return None
        self._offset_m += error
        self.reports += 1
        return (f"lost steps: the cart is {error * 1e3:+.1f} mm from where the device's "
                f'steps since the ARM put it (encoder.cart_counts_per_m and '
                f'stepper.microsteps_per_m as calibrated; more than '
                f'{self.tolerance_m * 1e3:g} mm)')


class RateTracker:
    """Keeps the device on the stepper driver's microstep totals, not only its rates.

    The device runs at the newest COMMAND's rate from its next tick; a command that
    misses its tick leaves the previous rate for one tick more, and the cart falls behind
    or ahead of the total the stepper driver (and the estimator's model of the applied
    acceleration) counts on. So each command's rate gets a small correction towards that
    total: from the newest STATE (steps at ``t_n`` and the rate to ``t_n+1``) the device's
    position at ``t_n+2`` under the command's rate is predicted exactly (spec 6.3), and
    compared with the command's total, one tick late (the actuation delay) and moved on by
    its rate for each tick the command answers an older sample. The first command after
    an ARM fixes the offset between the two counts. An error within ``DEADBAND_STEPS``
    (the rounding of both sides) is left alone; a larger one is corrected by
    ``GAIN`` of it per tick, at most ``CORRECTION_SHARE`` of the acceleration limit's
    change per tick; one beyond ``REFERENCE_STEPS`` (the host stalled while the device
    held a rate) is not chased: the offset moves instead (counted in ``rereferenced``).

    Parameters
    ----------
    microsteps_per_m, max_acceleration_m_s2 : float
    dt_s : float
        The device tick (s).
    """

    DEADBAND_STEPS = 1.0
    GAIN = 0.25
    CORRECTION_SHARE = 0.25
    REFERENCE_STEPS = 400.0
    """5 mm at 80000 steps/m."""

    def __init__(self, microsteps_per_m: float, max_acceleration_m_s2: float,
                 dt_s: float) -> None:
        self.dt_s = dt_s
        self._max_correction_hz = self.CORRECTION_SHARE * max_acceleration_m_s2 * \
            microsteps_per_m * dt_s
        self.offset: float | None = None
        self.error_steps = 0.0
        self.rereferenced = 0

    def restart(self) -> None:
        """The device was armed again: the next command fixes the offset anew."""
        self.offset = None
        self.error_steps = 0.0

    def rate_hz(self, rate_hz: float, total: int, ticks_behind: int, steps_n: int,
                rate_n_millisteps_s: int) -> float:
        """The rate to send for a command (Hz); ``ticks_behind``: newest STATE - its sample."""
        dt = self.dt_s
        predicted = steps_n + rate_n_millisteps_s * 1e-6 + rate_hz * dt
        planned = total + rate_hz * dt * max(ticks_behind, 0)
        if self.offset is None:
            self.offset = predicted - planned
            return rate_hz
        error = planned + self.offset - predicted
        self.error_steps = error
        if abs(error) > self.REFERENCE_STEPS:
            self.offset -= error  # the offset that makes this error 0: followed from here
            self.rereferenced += 1
            return rate_hz
        if abs(error) <= self.DEADBAND_STEPS:
            return rate_hz
        correction = self.GAIN * error / dt
        limit = self._max_correction_hz
        return rate_hz + (limit if correction > limit else -limit if correction < -limit
                          else correction)
