"""The simulated rig: the plant behind two encoders and a pulse generator.

It takes only what a rig could be given: a stepper command whose microstep total the cart
can reach from where it was within the step-rate limit, a rate within that limit, and a
push on the pendulum up to ``safety.max_push_rad_s``; anything else is rejected with the
reason (MessageError) and changes nothing. A plant state that is not finite is a fault
(``fault`` says why): the rig then stops and takes nothing more. The rail's end stops
are not simulated as a collision: reaching one is counted (``end_stop_hits``).

The plant effects of ``effects.*`` (docs/rig_like.md) act here as in the offline runner:
the plant takes the tip mass, pivot friction, drive lag, lost steps and actuation delay,
the encoders the noise and jitter. A sample's reading is drawn once, so a resent sample
carries the same counts.
"""

from __future__ import annotations

import math

from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import EncoderCounts, PlantState
from cip_ros.core.scenarios import Scenario
from cip_ros.core.sensors import Encoders
from cip_ros.sim.pulse_generator import PulseGenerator

RATE_TOLERANCE = 1e-9
"""Relative slack on the step-rate limit (a rate computed at exactly v_max)."""


class SimulatedRig:
    """Plant, encoders and pulse generator of one simulated run."""

    def __init__(self, config: Config, scenario: Scenario) -> None:
        self.config = config
        self.plant = CartPendulumPlant(config.plant, config.stepper, config.dt_s,
                                       scenario.initial_state, config.effects)
        self.encoders = Encoders(config.encoder, config.effects, config.dt_s)
        self._reading: tuple[int, EncoderCounts] | None = None
        stepper = config.stepper
        self.pulses = PulseGenerator(config.dt_s, stepper.microsteps_per_m,
                                     stepper.max_acceleration_m_s2,
                                     config.safety.pulse_timeout_s)
        self._max_rate_hz = stepper.max_velocity_m_s * stepper.microsteps_per_m * (
            1.0 + RATE_TOLERANCE)
        self._max_steps_per_sample = self._max_rate_hz * config.dt_s
        self._max_push = config.safety.max_push_rad_s
        self._end_stop_m = config.safety.end_stop_m
        self._samples_since_command = 0
        self._offset_microsteps = 0  # the plant's total minus the commands' (re-arms)
        self.end_stop_hits = 0
        self.fault: str | None = None

    @property
    def state(self) -> PlantState:
        """The true state at the current sample."""
        return self.plant.state

    def counts(self) -> EncoderCounts:
        """The encoder reading of the current sample (the same however often it is asked)."""
        reading = self._reading
        if reading is None or reading[0] != self.plant.sample:
            reading = (self.plant.sample, self.encoders.read(self.plant.state))
            self._reading = reading
        return reading[1]

    def check_command(self, rate_hz: float, total_microsteps: int) -> None:
        """Raise MessageError unless the cart can follow this command in the next sample.

        The rate must be within the step-rate limit, and the total reachable from the
        last commanded total within the samples since it at that limit (plus one
        microstep of rounding). A pulse generator that its timeout disarmed takes only a
        command from rest, and its total is then a new reference (as a device's after an
        ARM).
        """
        if not abs(rate_hz) <= self._max_rate_hz:
            raise MessageError(f'step rate {rate_hz!r} Hz is beyond the limit '
                               f'stepper.max_velocity_m_s x stepper.microsteps_per_m = '
                               f'{self._max_rate_hz / (1.0 + RATE_TOLERANCE):g} Hz')
        refusal = self.pulses.refusal(rate_hz)
        if refusal is not None:
            raise MessageError(refusal)
        if not self.pulses.armed:
            return
        total_microsteps += self._offset_microsteps
        reachable = self._max_steps_per_sample * (self._samples_since_command + 1) + 1.0
        jump = total_microsteps - self.plant.total_microsteps
        if not abs(jump) <= reachable:
            raise MessageError(f'stepper total {total_microsteps} is {jump} microsteps from the '
                               f"cart's {self.plant.total_microsteps}; at most {reachable:.0f} "
                               f'are reachable in {self._samples_since_command + 1} sample(s)')

    def apply(self, rate_hz: float, total_microsteps: int) -> bool:
        """Advance one sample under a command (checked with ``check_command`` first).

        True when the command re-armed the pulse generator.
        """
        if not self.pulses.armed:
            self._offset_microsteps = self.plant.total_microsteps - total_microsteps
        rearmed = self.pulses.apply(rate_hz, total_microsteps + self._offset_microsteps)
        self._samples_since_command = 0
        self._advance()
        return rearmed

    def coast(self) -> tuple[str, ...]:
        """Advance one sample without a command; the pulse generator's events."""
        events = self.pulses.idle()
        self._samples_since_command += 1
        self._advance()
        return events

    def _advance(self) -> None:
        if self.fault is not None:
            return
        before = self.plant.state
        if not math.isfinite(before[0] + before[1] + before[2] + before[3]):
            self.fault = f'the simulated state {tuple(before)} is not finite'
            return
        try:
            self.plant.advance(self.pulses.rate_hz, self.pulses.total_microsteps)
        except (ArithmeticError, ValueError) as err:  # math.sin(inf) is a ValueError
            self.fault = f'the simulation failed at state {tuple(self.plant.state)}: {err}'
            return
        state = self.plant.state
        if not math.isfinite(state[0] + state[1] + state[2] + state[3]):
            self.fault = f'the simulated state {tuple(state)} is not finite'
            return
        if not -self._end_stop_m < state[0] < self._end_stop_m:
            self.end_stop_hits += 1

    def push(self, rate_change_rad_s: float) -> None:
        """A push on the pendulum (rad/s of theta_dot), up to ``safety.max_push_rad_s``."""
        if not abs(rate_change_rad_s) <= self._max_push:
            raise MessageError(f'push {rate_change_rad_s!r} rad/s is beyond '
                               f'safety.max_push_rad_s = {self._max_push:g} rad/s')
        self.plant.push(rate_change_rad_s)

    @property
    def at_end_stop(self) -> bool:
        """Whether the cart is at or beyond an end stop now."""
        return not -self._end_stop_m < self.plant.state[0] < self._end_stop_m
