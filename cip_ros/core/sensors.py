"""Encoder quantisation and the conversion from counts to SI joint positions."""

from __future__ import annotations

import math

from cip_ros.core.config import EncoderConfig
from cip_ros.core.errors import MessageError
from cip_ros.core.records import EncoderCounts, JointPositions, PlantState


class Encoders:
    """The rig's two encoders, zeroed at the cart's home and the upright pendulum.

    A reading is the position rounded to the nearest count, so the quantisation
    error is uniform in +-1/2 count with variance (1 count)^2 / 12.
    """

    def __init__(self, config: EncoderConfig) -> None:
        self.cart_counts_per_m = config.cart_counts_per_m
        self.pendulum_counts_per_rad = config.pendulum_counts_per_rev / (2.0 * math.pi)

    @property
    def cart_resolution_m(self) -> float:
        """One cart count (m)."""
        return 1.0 / self.cart_counts_per_m

    @property
    def pendulum_resolution_rad(self) -> float:
        """One pendulum count (rad)."""
        return 1.0 / self.pendulum_counts_per_rad

    def read(self, state: PlantState) -> EncoderCounts:
        """Quantised counts of a true state."""
        return EncoderCounts(math.floor(state[0] * self.cart_counts_per_m + 0.5),
                             math.floor(state[2] * self.pendulum_counts_per_rad + 0.5))

    def to_positions(self, counts: EncoderCounts) -> JointPositions:
        """Counts to metres and radians."""
        cart, pendulum = counts
        if not (math.isfinite(cart) and math.isfinite(pendulum)):
            raise MessageError(f'encoder counts {tuple(counts)} are not finite')
        return JointPositions(cart / self.cart_counts_per_m,
                              pendulum / self.pendulum_counts_per_rad)
