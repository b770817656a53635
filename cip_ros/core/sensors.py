"""Encoder quantisation and the conversion from counts to SI joint positions."""

from __future__ import annotations

import math

from cip_ros.core.config import EncoderConfig
from cip_ros.core.errors import MessageError
from cip_ros.core.records import EncoderCounts, JointPositions, PlantState


class Encoders:
    """The rig's two encoders: quantisation (``read``) and calibrated positions.

    ``read`` is the simulated hardware, zeroed at the cart's home and the upright
    pendulum: a reading is the position rounded to the nearest count, so the
    quantisation error is uniform in +-1/2 count with variance (1 count)^2 / 12.
    ``to_positions`` applies the calibration of EncoderConfig (zero counts and signs) and
    wraps the pendulum angle into [-pi, pi], so an encoder zeroed while the pendulum
    hangs reads upright as 0 once ``pendulum_upright_counts`` is half a revolution.
    """

    def __init__(self, config: EncoderConfig) -> None:
        self.cart_counts_per_m = config.cart_counts_per_m
        self.pendulum_counts_per_rad = config.pendulum_counts_per_rev / (2.0 * math.pi)
        self._cart_zero = config.cart_zero_counts
        self._pendulum_zero = config.pendulum_upright_counts
        self._cart_sign = config.cart_sign
        self._pendulum_sign = config.pendulum_sign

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
        # Divisions, not products with reciprocals: the calibrated default reads exactly
        # counts / resolution.
        theta = (pendulum - self._pendulum_zero) / self.pendulum_counts_per_rad
        theta *= self._pendulum_sign
        if not -math.pi <= theta < math.pi:
            theta = math.remainder(theta, 2.0 * math.pi)
        x = (cart - self._cart_zero) / self.cart_counts_per_m * self._cart_sign
        return JointPositions(x, theta)
