"""Encoder quantisation and the conversion from counts to SI joint positions."""

from __future__ import annotations

import math

import numpy as np

from cip_ros.core.config import EncoderConfig, PlantEffects
from cip_ros.core.errors import MessageError
from cip_ros.core.records import EncoderCounts, JointPositions, PlantState

NORMALS_BLOCK = 4096
"""Readings whose random draws are made at once."""


class Encoders:
    """The rig's two encoders: quantisation (``read``) and calibrated positions.

    ``read`` is the simulated hardware, zeroed at the cart's home and the upright
    pendulum: a reading is the position rounded to the nearest count, so the
    quantisation error is uniform in +-1/2 count with variance (1 count)^2 / 12.
    ``to_positions`` applies the calibration of EncoderConfig (zero counts and signs) and
    wraps the pendulum angle into [-pi, pi], so an encoder zeroed while the pendulum
    hangs reads upright as 0 once ``pendulum_upright_counts`` is half a revolution.

    With ``effects`` (``cart_noise_counts``, ``pendulum_noise_counts``, ``sample_jitter_s``)
    a reading is of the state at a jittered instant t + delta, delta Gaussian with std
    ``sample_jitter_s`` clipped to half a sample ``dt_s``, extrapolated to first order with
    the state's velocities, plus Gaussian noise in counts, then rounded. Each reading draws
    three standard normals (jitter, cart, pendulum) from numpy's PCG64 seeded with
    ``effects.seed`` whichever effects are on, so switching one effect leaves the others'
    draws as they were.
    """

    def __init__(self, config: EncoderConfig, effects: PlantEffects | None = None,
                 dt_s: float = 0.001) -> None:
        self.cart_counts_per_m = config.cart_counts_per_m
        self.pendulum_counts_per_rad = config.pendulum_counts_per_rev / (2.0 * math.pi)
        self._cart_zero = config.cart_zero_counts
        self._pendulum_zero = config.pendulum_upright_counts
        self._cart_sign = config.cart_sign
        self._pendulum_sign = config.pendulum_sign
        effects = effects or PlantEffects()
        self._cart_noise = effects.cart_noise_counts
        self._pendulum_noise = effects.pendulum_noise_counts
        self._jitter_s = effects.sample_jitter_s
        self._max_jitter_s = 0.5 * dt_s
        self.plain = not (self._cart_noise or self._pendulum_noise or self._jitter_s)
        """Whether a reading is the plain rounding of the true state (no noise, no jitter)."""
        self._rng = np.random.Generator(np.random.PCG64(effects.seed))
        self._normals: list[list[float]] = []

    @property
    def calibration(self) -> tuple[float, float, float, float]:
        """(cart zero counts, cart sign, pendulum upright counts, pendulum sign)."""
        return self._cart_zero, self._cart_sign, self._pendulum_zero, self._pendulum_sign

    @property
    def cart_resolution_m(self) -> float:
        """One cart count (m)."""
        return 1.0 / self.cart_counts_per_m

    @property
    def pendulum_resolution_rad(self) -> float:
        """One pendulum count (rad)."""
        return 1.0 / self.pendulum_counts_per_rad

    def read(self, state: PlantState) -> EncoderCounts:
        """Quantised counts of a true state (with the noise and jitter of the effects)."""
        if self.plain:
            return EncoderCounts(math.floor(state[0] * self.cart_counts_per_m + 0.5),
                                 math.floor(state[2] * self.pendulum_counts_per_rad + 0.5))
        normals = self._normals
        if not normals:
            normals.extend(self._rng.standard_normal((NORMALS_BLOCK, 3)).tolist()[::-1])
        jitter, cart, pendulum = normals.pop()
        delta = min(max(jitter * self._jitter_s, -self._max_jitter_s), self._max_jitter_s)
        x = state[0] + state[1] * delta
        theta = state[2] + state[3] * delta
        return EncoderCounts(
            math.floor(x * self.cart_counts_per_m + cart * self._cart_noise + 0.5),
            math.floor(theta * self.pendulum_counts_per_rad + pendulum * self._pendulum_noise
                       + 0.5))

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
