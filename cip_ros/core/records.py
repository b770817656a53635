"""Typed records passed between the loop's stages, with units in the field names.

NamedTuples rather than dataclasses: they are built a few times per 1 ms sample and
construct several times faster, which the offline runner's speed target needs.
"""

from __future__ import annotations

from typing import NamedTuple


class PlantState(NamedTuple):
    """State of the cart and pendulum, theta measured from upright."""

    cart_position_m: float
    cart_velocity_m_s: float
    pendulum_angle_rad: float
    pendulum_rate_rad_s: float


class EncoderCounts(NamedTuple):
    """Raw encoder readings as the rig's hardware delivers them."""

    cart_counts: int
    pendulum_counts: int


class JointPositions(NamedTuple):
    """Measured joint positions in SI units."""

    cart_position_m: float
    pendulum_angle_rad: float


class ControlCommand(NamedTuple):
    """Controller output for one sample."""

    acceleration_m_s2: float
    sliding_variable: float
    integral_state_m_s: float


class StepperCommand(NamedTuple):
    """What the stepper driver issues for one sample.

    ``total_microsteps`` counts every microstep issued since start (signed), so a
    receiver that misses a message still knows where the cart is.
    """

    step_rate_hz: float
    total_microsteps: int
    applied_acceleration_m_s2: float
    acceleration_limited: bool
    rate_limited: bool
