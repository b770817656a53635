"""Zeroing the rig's encoders from raw counts, ROS-free (the encoder driver's services).

The encoder driver keeps the raw counts of the last ``window_s`` seconds in a
:class:`CountsWindow`; a calibration takes the counts of that window when the joint
in question has stood still through it (a spread of at most ``still_counts``) and
returns the new value of the calibration parameter, which the driver then sets, so
that ``ros2 param dump`` saves it. The procedure is in docs/rig.md:

- ``zero_cart``: the cart stands at its home position now; ``encoder.cart_zero_counts``
  becomes the current count (x = 0 here).
- ``zero_pendulum_hanging``: the pendulum hangs at rest now; upright is half a
  revolution away, so ``encoder.pendulum_upright_counts`` becomes the current count
  plus half of ``encoder.pendulum_counts_per_rev``. The sign (``encoder.pendulum_sign``)
  is checked by hand: tilting the tip towards +x must make theta grow.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

from cip_ros.core.records import EncoderCounts
from cip_ros.device.errors import CalibrationError

WINDOW_S = 0.5
"""How long the joint must have stood still (s)."""
STILL_COUNTS = 2
"""Largest spread (max - min) of the counts over the window that counts as still."""
MIN_COVERAGE = 0.8
"""The samples must span this share of the window."""


class Calibrated(NamedTuple):
    """A calibration's result: the parameter, its new value, and why."""

    parameter: str
    value: float
    message: str


class CountsWindow:
    """The raw counts of the last ``window_s`` seconds, by sample stamp."""

    def __init__(self, window_s: float = WINDOW_S, still_counts: int = STILL_COUNTS,
                 capacity: int = 4096) -> None:
        self.window_ns = int(window_s * 1e9)
        self.still_counts = still_counts
        self._samples: deque[tuple[int, int, int]] = deque(maxlen=capacity)

    def add(self, stamp_ns: int, counts: EncoderCounts) -> None:
        """One sample (its stamp and raw counts)."""
        self._samples.append((stamp_ns, int(counts[0]), int(counts[1])))

    def _recent(self, joint: int, what: str) -> list[int]:
        if not self._samples:
            raise CalibrationError('no encoder sample has come yet: is the rig bridge '
                                     '(or plant_sim) active?')
        newest = self._samples[-1][0]
        recent = [s for s in self._samples if newest - s[0] <= self.window_ns]
        span = newest - recent[0][0]
        if span < MIN_COVERAGE * self.window_ns:
            raise CalibrationError(f'only {span * 1e-9:.2f} s of samples so far; the {what} '
                                     f'must be seen still for {self.window_ns * 1e-9:g} s')
        values = [s[joint] for s in recent]
        spread = max(values) - min(values)
        if spread > self.still_counts:
            raise CalibrationError(f'the {what} is not still: its counts moved by {spread} '
                                     f'over the last {self.window_ns * 1e-9:g} s (at most '
                                     f'{self.still_counts} allowed)')
        return values

    def zero_cart(self, old_counts: float) -> Calibrated:
        """``encoder.cart_zero_counts``: the cart's count now (it stands at home)."""
        values = self._recent(1, 'cart')
        zero = float(_middle(values))
        return Calibrated('encoder.cart_zero_counts', zero,
                          f'encoder.cart_zero_counts = {zero:g} (was {old_counts:g}): x = 0 m '
                          f"at the cart's position now")

    def zero_pendulum_hanging(self, counts_per_rev: float, old_counts: float) -> Calibrated:
        """``encoder.pendulum_upright_counts``: the count now plus half a revolution."""
        values = self._recent(2, 'pendulum')
        upright = float(_middle(values)) + 0.5 * counts_per_rev
        return Calibrated('encoder.pendulum_upright_counts', upright,
                          f'encoder.pendulum_upright_counts = {upright:g} (was '
                          f'{old_counts:g}): the count hanging now plus half a revolution '
                          f'({0.5 * counts_per_rev:g}); check encoder.pendulum_sign by tilting '
                          f'the tip towards +x: theta must grow')


def _middle(values: list[int]) -> float:
    """The middle of the range of ``values``, to a whole count when it is one."""
    middle = 0.5 * (min(values) + max(values))
    return float(round(middle)) if middle == round(middle) else middle
