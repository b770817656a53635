"""Fail-safe logic of the loop, ROS-free: watchdogs, rail soft limits, falls, arming.

The nodes stay thin adapters around these pieces:

- ``Watchdog`` and ``StopRamp`` time a stream of samples on a steady clock. The
  stepper driver ramps the cart to standstill at its acceleration limit once
  commands have been missing for ``safety.command_timeout_s``, one stop sample per
  elapsed sample period, so a late timer does not soften the ramp.
- ``RailGuard`` brakes the cart before the soft limit: a command is refused when,
  after one more sample at the velocity it asks for, the braking distance
  v^2 / (2 a_max) would no longer fit before +-``safety.soft_limit_m``.
- ``ArmingSupervisor`` is the controller's arm/disarm state machine: it trips
  (disarms, latched) when the pendulum falls past ``safety.fall_angle_rad``, when the
  cart's stopping point leaves the soft limits, or when the state goes stale; it
  re-arms only on request and only from a safe state.

A disarmed or starved controller publishes no command; the stepper's watchdog is
then the single path that stops the cart. The worst-case stop time from the last
command is ``stop_time_bound_s``: the timeout, plus v_max / a_max, plus a margin for
the scheduling of a machine that is not real-time.

The rail is an assumption: the paper gives no rail length. The defaults take end
stops at +-0.5 m and soft limits at +-0.45 m; the paper's stabilisation runs peak at
0.34 m (ILQR), so nominal runs never come near them.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import StrEnum
import math
from typing import Any

from cip_ros.core.config import SafetyConfig
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.health import Health
from cip_ros.core.records import PlantState

SCHEDULING_MARGIN_S = 0.1
"""Allowance for timer gaps and process scheduling in ``stop_time_bound_s`` (s)."""


TELL_S = 0.1
"""After a device (or the simulated pulse generator) stopped the cart on its own, it is
not armed again for this long (s): the loop hears of it first (``device/armed`` false),
so a command from a loop that has not yet heard cannot arm it again."""


def check_stamp_order(stamp_ns: int, last_ns: int) -> None:
    """Raise MessageError when a sample is older than the last one taken (a repeat is not)."""
    if stamp_ns < last_ns:
        raise MessageError(f'stamp {stamp_ns} ns is older than the last sample {last_ns} ns')


def check_sample_age(stamp_ns: int, now_ns: int, max_age_ns: int) -> None:
    """Raise MessageError when a wall-clock stamp is older than ``max_age_ns``."""
    age = now_ns - stamp_ns
    if age > max_age_ns:
        raise MessageError(f'stamp is {age * 1e-9:.3f} s old > safety.max_input_age_s = '
                           f'{max_age_ns * 1e-9:g} s')


def check_not_future(stamp_ns: int, reference_ns: int, tolerance_ns: int) -> None:
    """Raise MessageError when a stamp lies more than ``tolerance_ns`` after the reference.

    The reference is the receiver's wall clock in real time, and in lock-step the newest
    sample it knows (the simulation's /clock, or the newest encoder sample it has seen):
    no input of the loop can be newer than the sample it derives from.
    """
    ahead = stamp_ns - reference_ns
    if ahead > tolerance_ns:
        raise MessageError(f'stamp lies {ahead * 1e-9:.6f} s ahead of the newest known time > '
                           f'safety.max_future_s = {tolerance_ns * 1e-9:g} s')


def braking_distance_m(velocity_m_s: float, deceleration_m_s2: float) -> float:
    """Distance to standstill at constant deceleration, v^2 / (2 a) (m)."""
    if not deceleration_m_s2 > 0.0:
        raise ConfigError(f'braking deceleration = {deceleration_m_s2!r} m/s^2 must be > 0')
    return velocity_m_s * velocity_m_s / (2.0 * deceleration_m_s2)


def stop_time_bound_s(command_timeout_s: float, max_velocity_m_s: float,
                      max_acceleration_m_s2: float,
                      margin_s: float = SCHEDULING_MARGIN_S) -> float:
    """Worst-case time from the last command to a standing cart (s).

    The watchdog waits ``command_timeout_s``, then ramps from at most v_max at a_max;
    ``margin_s`` covers the watchdog's look-up period (5 ms) and process scheduling.
    """
    return command_timeout_s + max_velocity_m_s / max_acceleration_m_s2 + margin_s


class RailGuard:
    """Soft limits of the cart rail, kept by braking at the acceleration limit.

    A sample that would hold velocity v' from position x is allowed while
    x + v' dt + v'^2 / (2 a) stays inside the soft limit (on the side the cart moves
    to). Braking one sample at a from velocity v shortens the remaining stopping
    distance by v dt - a dt^2 / 2 >= (v - a dt) dt, so once a sample is allowed the
    brake always stops the cart inside the limit: the limit is never crossed by the
    commanded motion, whatever the controller asks.

    Parameters
    ----------
    soft_limit_m : float
        Allowed |x| (m).
    deceleration_m_s2 : float
        Braking deceleration, the stepper's acceleration limit (m/s^2).
    dt_s : float
        Sample time (s).
    """

    def __init__(self, soft_limit_m: float, deceleration_m_s2: float, dt_s: float) -> None:
        if not soft_limit_m > 0.0:
            raise ConfigError(f'safety.soft_limit_m = {soft_limit_m!r} m must be > 0')
        if not deceleration_m_s2 > 0.0:
            raise ConfigError(f'braking deceleration = {deceleration_m_s2!r} m/s^2 must be > 0')
        if not dt_s > 0.0:
            raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
        self.soft_limit_m = soft_limit_m
        self.deceleration_m_s2 = deceleration_m_s2
        self.dt_s = dt_s
        self._inv_2a = 1.0 / (2.0 * deceleration_m_s2)

    def stopping_point_m(self, position_m: float, velocity_m_s: float) -> float:
        """Where the cart comes to rest if it brakes now (m)."""
        return position_m + velocity_m_s * abs(velocity_m_s) * self._inv_2a

    def must_brake(self, position_m: float, next_velocity_m_s: float) -> bool:
        """True when holding ``next_velocity_m_s`` for one sample would overrun the limit."""
        v = next_velocity_m_s
        if v > 0.0:
            return position_m + v * self.dt_s + v * v * self._inv_2a > self.soft_limit_m
        if v < 0.0:
            return position_m + v * self.dt_s - v * v * self._inv_2a < -self.soft_limit_m
        return False


class Watchdog:
    """Deadline on a stream of samples, in integer nanoseconds of a steady clock.

    Parameters
    ----------
    timeout_s : float
        Longest allowed gap between two ``feed`` calls (s).
    """

    def __init__(self, timeout_s: float) -> None:
        if not timeout_s > 0.0:
            raise ConfigError(f'watchdog timeout = {timeout_s!r} s must be > 0')
        self.timeout_ns = int(round(timeout_s * 1e9))
        self.last_ns: int | None = None

    def feed(self, now_ns: int) -> None:
        """A sample arrived at ``now_ns``."""
        self.last_ns = now_ns

    def age_s(self, now_ns: int) -> float:
        """Time since the last sample (s); infinite before the first."""
        if self.last_ns is None:
            return math.inf
        return (now_ns - self.last_ns) * 1e-9

    def expired(self, now_ns: int) -> bool:
        """True when samples have started and the last is older than the timeout."""
        return self.last_ns is not None and now_ns - self.last_ns > self.timeout_ns


class StopRamp:
    """Paces a ramp to standstill by elapsed time: one stop sample per sample period.

    Parameters
    ----------
    dt_s : float
        Sample time (s).
    max_catch_up : int
        Most stop samples issued at once after a late timer tick.
    """

    def __init__(self, dt_s: float, max_catch_up: int = 50) -> None:
        if not dt_s > 0.0:
            raise ConfigError(f'sample time dt = {dt_s!r} s must be > 0')
        self.dt_ns = int(round(dt_s * 1e9))
        self.max_catch_up = max_catch_up
        self._issued_ns = 0

    def start(self, now_ns: int) -> None:
        """Begin the ramp: the first stop sample is due at ``now_ns``."""
        self._issued_ns = now_ns - self.dt_ns

    def due(self, now_ns: int) -> int:
        """Stop samples due since the last call (0 or more)."""
        n = (now_ns - self._issued_ns) // self.dt_ns
        if n <= 0:
            return 0
        if n > self.max_catch_up:
            self._issued_ns = now_ns
            return self.max_catch_up
        self._issued_ns += n * self.dt_ns
        return int(n)


class ArmState(StrEnum):
    """Whether the controller may command the cart."""

    ARMED = 'armed'
    DISARMED = 'disarmed'
    """Not armed yet, or disarmed on request."""
    TRIPPED = 'tripped'
    """Disarmed by a fault (fall, rail, stale state); latched until re-armed."""


@dataclass(frozen=True)
class ArmingLimits:
    """Thresholds of the controller's supervisor (rad, rad/s, m, m/s, m/s^2, s)."""

    fall_angle_rad: float = 0.5
    arm_angle_rad: float = 0.2
    arm_rate_rad_s: float = 0.5
    arm_speed_m_s: float = 0.05
    soft_limit_m: float = SafetyConfig().soft_limit_m
    deceleration_m_s2: float = 20.0
    state_timeout_s: float = 0.2

    def __post_init__(self) -> None:
        for name in ('fall_angle_rad', 'arm_angle_rad', 'arm_rate_rad_s', 'arm_speed_m_s',
                     'soft_limit_m', 'deceleration_m_s2', 'state_timeout_s'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ConfigError(f'{name} = {value!r} must be a finite number > 0')
        if not self.arm_angle_rad < self.fall_angle_rad:
            raise ConfigError(f'safety.arm_angle_rad = {self.arm_angle_rad!r} must be < '
                              f'safety.fall_angle_rad = {self.fall_angle_rad!r}: an armed '
                              f'controller would trip at once')

    @classmethod
    def from_config(cls, safety: SafetyConfig, deceleration_m_s2: float) -> ArmingLimits:
        """The supervisor's limits from the safety configuration."""
        return cls(safety.fall_angle_rad, safety.arm_angle_rad, safety.arm_rate_rad_s,
                   safety.arm_speed_m_s, safety.soft_limit_m, deceleration_m_s2,
                   safety.state_timeout_s)


class ArmingSupervisor:
    """The controller's arm/disarm state machine.

    ``check`` runs on every state estimate while armed and trips on a fall or on a
    stopping point outside the soft limits; ``check_fresh`` trips on a stale state.
    A trip is latched: only ``arm`` leaves it, and ``arm`` succeeds only from a safe
    state (upright and slow pendulum, slow cart inside the rail, fresh estimate).
    """

    def __init__(self, limits: ArmingLimits) -> None:
        self.limits = limits
        self._rail = RailGuard(limits.soft_limit_m, limits.deceleration_m_s2, 1.0)
        self.state = ArmState.DISARMED
        self.armed = False
        self.reason = 'not armed yet'
        self.trips = 0
        self.arms = 0

    def set_limits(self, limits: ArmingLimits) -> None:
        """New thresholds; the arm state is kept."""
        self.limits = limits
        self._rail = RailGuard(limits.soft_limit_m, limits.deceleration_m_s2, 1.0)

    def check(self, state: PlantState) -> bool:
        """Trip on a fall or a rail overrun; True while the controller stays armed."""
        reason = _trip_reason(state, self.limits, self._rail)
        if reason is not None:
            self.trip(reason)
            return False
        return True

    def refusal(self, limits: ArmingLimits, state: PlantState | None) -> str | None:
        """Why new ``limits`` must be refused now: armed, and ``state`` would trip them."""
        if not self.armed or state is None:
            return None
        rail = RailGuard(limits.soft_limit_m, limits.deceleration_m_s2, 1.0)
        reason = _trip_reason(state, limits, rail)
        return None if reason is None else (f'refused while armed: the present state would '
                                            f'trip at once ({reason}); disarm first')

    def check_fresh(self, age_s: float) -> bool:
        """Trip when armed and the newest state is older than the timeout."""
        timeout = self.limits.state_timeout_s
        if self.armed and age_s > timeout:
            self.trip(f'state estimate stale: none for {age_s:.3f} s > '
                      f'safety.state_timeout_s = {timeout:g} s')
            return False
        return True

    def unsafe_reason(self, state: PlantState | None, age_s: float) -> str | None:
        """Why arming from ``state`` (received ``age_s`` ago) is unsafe; None if it is safe."""
        lim = self.limits
        if state is None:
            return 'no state estimate received yet'
        if not age_s <= lim.state_timeout_s:
            return (f'state estimate stale: the newest is {age_s:.3f} s old > '
                    f'safety.state_timeout_s = {lim.state_timeout_s:g} s')
        x, v, theta, rate = state
        if not abs(theta) <= lim.arm_angle_rad:
            return (f'pendulum not upright: |theta| = {abs(theta):.3f} rad > '
                    f'safety.arm_angle_rad = {lim.arm_angle_rad:g} rad')
        if not abs(rate) <= lim.arm_rate_rad_s:
            return (f'pendulum moving: |theta_dot| = {abs(rate):.3f} rad/s > '
                    f'safety.arm_rate_rad_s = {lim.arm_rate_rad_s:g} rad/s')
        if not abs(v) <= lim.arm_speed_m_s:
            return (f'cart moving: |x_dot| = {abs(v):.3f} m/s > '
                    f'safety.arm_speed_m_s = {lim.arm_speed_m_s:g} m/s')
        stop = self._rail.stopping_point_m(x, v)
        if not abs(stop) <= lim.soft_limit_m:
            return (f'cart outside the rail: stopping point x = {stop:.3f} m beyond '
                    f'safety.soft_limit_m = +-{lim.soft_limit_m:g} m')
        return None

    def arm(self, state: PlantState | None, age_s: float) -> tuple[bool, str]:
        """Arm if the state is safe; (success, message with the reason)."""
        if self.armed:
            return True, 'already armed'
        why = self.unsafe_reason(state, age_s)
        if why is not None:
            return False, f'cannot arm: {why}'
        self.state, self.armed = ArmState.ARMED, True
        self.reason = 'armed'
        self.arms += 1
        return True, 'armed'

    def disarm(self, reason: str = 'disarmed on request') -> None:
        """Disarm without a fault (a request); a trip stays a trip."""
        if self.state is ArmState.TRIPPED:
            return
        self.state, self.armed = ArmState.DISARMED, False
        self.reason = reason

    def trip(self, reason: str) -> None:
        """Disarm because of a fault; latched until ``arm``."""
        self.state, self.armed = ArmState.TRIPPED, False
        self.reason = reason
        self.trips += 1

    def status(self) -> tuple[Health, str, list[tuple[str, Any]]]:
        """Armed OK, disarmed WARN, tripped ERROR: level, message with the reason, values."""
        level = {ArmState.ARMED: Health.OK, ArmState.DISARMED: Health.WARN,
                 ArmState.TRIPPED: Health.ERROR}[self.state]
        message = self.state.value if self.armed else f'{self.state.value}: {self.reason}'
        return level, message, [('armed', self.armed), ('state', self.state.value),
                                ('reason', self.reason), ('trips', self.trips),
                                ('arms', self.arms)]


def _trip_reason(state: PlantState, limits: ArmingLimits, rail: RailGuard) -> str | None:
    """Why an armed controller must trip on ``state`` (a fall, a rail overrun), or None."""
    fall = limits.fall_angle_rad
    theta = state[2]
    if not -fall <= theta <= fall:  # NaN trips too
        return f'pendulum fell: |theta| = {abs(theta):.3f} rad > safety.fall_angle_rad = ' \
               f'{fall:g} rad'
    stop = rail.stopping_point_m(state[0], state[1])
    limit = limits.soft_limit_m
    if not -limit <= stop <= limit:
        return (f'cart would stop at x = {stop:.3f} m (x = {state[0]:.3f} m, v = '
                f'{state[1]:.3f} m/s), beyond safety.soft_limit_m = +-{limit:g} m')
    return None


class SinglePublisher:
    """A loop input that must have one publisher: counts, contests, unused samples.

    A message carries nothing that tells its publisher (rclpy's EventsExecutor hands no
    message info), so a second publisher's samples cannot be told from the owner's: while
    the topic has more than one, none of its samples is used (:attr:`contested`), and
    the node enters its safe state once.
    """

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.publishers = 0
        self.contested: str | None = None
        """Why the topic's samples are not used (None while one publisher is left)."""
        self.unused = 0
        """Samples received while contested."""

    def count(self, publishers: int) -> str | None:
        """The publishers counted now; ``'contested'`` or ``'cleared'`` on a change."""
        self.publishers = publishers
        if publishers > 1 and self.contested is None:
            self.contested = (f'{publishers} publishers on {self.topic}, where only its owner '
                              f'may publish: their samples cannot be told apart and none is '
                              f'used')
            return 'contested'
        if publishers <= 1 and self.contested is not None:
            self.contested = None
            return 'cleared'
        return None


class CommandGate:
    """Which commands may move the cart: the stepper driver's rules against foreign ones.

    A command is followed only when it answers an encoder sample seen within the last
    ``memory`` samples and while the controller says it is armed. After a fault (a
    second commander among them: the command topic is a :class:`SinglePublisher` input)
    every command is refused (``refusing`` says why) until the controller arms again.
    """

    def __init__(self, memory: int) -> None:
        self._samples: deque[int] = deque(maxlen=max(1, memory))
        self._sample_set: set[int] = set()
        self.controller_armed = False
        self.refusing: str | None = None
        self.refused = 0

    def sample(self, stamp_ns: int) -> None:
        """An encoder sample stamped ``stamp_ns`` was seen."""
        samples = self._samples
        if len(samples) == samples.maxlen:
            self._sample_set.discard(samples[0])
        samples.append(stamp_ns)
        self._sample_set.add(stamp_ns)

    def armed(self, armed: bool) -> bool:
        """The controller's arm state; True when it ends a refusal (it armed again)."""
        resumed = armed and not self.controller_armed and self.refusing is not None
        if resumed:
            self.refusing = None
        self.controller_armed = armed
        return resumed

    def refuse(self, reason: str) -> None:
        """Refuse every command from now on (a fault), until the controller re-arms."""
        self.refusing = reason

    def check(self, stamp_ns: int) -> None:
        """Raise MessageError unless a command stamped ``stamp_ns`` may move the cart."""
        if stamp_ns not in self._sample_set:
            raise MessageError(f'stamp {stamp_ns} ns answers none of the last '
                               f'{self._samples.maxlen} encoder samples')
        if self.refusing is not None:
            self.refused += 1
            raise MessageError(f'refused: {self.refusing}')
        if not self.controller_armed:
            self.refused += 1
            raise MessageError('refused: the controller is not armed (controller/armed)')


class CommandWatchdog:
    """The stepper driver's watchdog: silence for ``timeout_s`` starts a paced stop ramp.

    ``look`` runs on a slow timer (every ``look_period_s``); a look that comes more than
    two periods after the last one means this process did not run, and the commands that
    came in meanwhile are queued behind it: it judges at the next look instead. While
    ramping, ``due`` says how many stop samples the elapsed time asks for
    (:class:`StopRamp`). A valid command (``fed``) ends the ramp.
    """

    def __init__(self, timeout_s: float, dt_s: float, look_period_s: float) -> None:
        self._deadline = Watchdog(timeout_s)
        self._ramp = StopRamp(dt_s)
        self._look_period_ns = int(look_period_s * 1e9)
        self._last_look_ns: int | None = None
        self.state = 'ok'
        """``ok``, ``ramping`` or ``stopped``."""
        self.stops = 0
        self.longest_gap_ns = 0
        """Longest gap between two valid commands since ``window`` was last called."""

    def retime(self, timeout_s: float) -> None:
        """A new timeout; the time of the last command is kept."""
        last = self._deadline.last_ns
        self._deadline = Watchdog(timeout_s)
        self._deadline.last_ns = last

    def fed(self, now_ns: int) -> bool:
        """A valid command at ``now_ns``; True when it ends a ramp or a stop."""
        last = self._deadline.last_ns
        if last is not None and now_ns - last > self.longest_gap_ns:
            self.longest_gap_ns = now_ns - last
        self._deadline.feed(now_ns)
        resumed = self.state != 'ok'
        self.state = 'ok'
        return resumed

    def look(self, now_ns: int) -> bool:
        """One look for silence; True when the ramp starts now."""
        last, self._last_look_ns = self._last_look_ns, now_ns
        if last is not None and now_ns - last > 2 * self._look_period_ns:
            return False  # this process did not run: judge at the next look
        if self.state != 'ok' or not self._deadline.expired(now_ns):
            return False
        self.start(now_ns)
        return True

    def start(self, now_ns: int) -> None:
        """Start the ramp now (silence, or a refusal)."""
        self.state = 'ramping'
        self.stops += 1
        self._ramp.start(now_ns)

    def due(self, now_ns: int) -> int:
        """Stop samples due while ramping (0 otherwise)."""
        return self._ramp.due(now_ns) if self.state == 'ramping' else 0

    def stopped(self) -> None:
        """The cart stands: the ramp is over."""
        self.state = 'stopped'

    def age_s(self, now_ns: int) -> float:
        """Time since the last valid command (s)."""
        return self._deadline.age_s(now_ns)

    def window(self) -> float:
        """The longest gap between commands since the last call (ms)."""
        gap, self.longest_gap_ns = self.longest_gap_ns, 0
        return gap * 1e-6
