"""Matched disturbance profiles d_m(t), eqs. (6)-(7)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
import math
from typing import Any

from cip_ros.core.errors import ConfigError


@dataclass(frozen=True)
class DisturbanceSegment:
    """d_m(t) on [start_s, end_s): a step, or a sine of absolute time.

    step: d_m = amplitude; sine: d_m = amplitude sin(omega t + phase).
    """

    kind: str
    start_s: float
    end_s: float
    amplitude_m_s2: float
    angular_frequency_rad_s: float = 0.0
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ('step', 'sine'):
            raise ConfigError(f'disturbance kind = {self.kind!r} is not one of step, sine')
        for name in ('start_s', 'end_s', 'amplitude_m_s2', 'angular_frequency_rad_s',
                     'phase_rad'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not \
                    math.isfinite(value):
                raise ConfigError(f'disturbance {name} = {value!r} is not a finite number')
        if not self.start_s >= 0.0:
            raise ConfigError(f'disturbance start_s = {self.start_s!r} must be >= 0')
        if not self.end_s > self.start_s:
            raise ConfigError(f'disturbance end_s = {self.end_s!r} must be > start_s = '
                              f'{self.start_s!r}')


class DisturbanceProfile:
    """Sum of segments; zero outside them."""

    def __init__(self, segments: Iterable[DisturbanceSegment] = ()) -> None:
        self.segments = tuple(segments)

    @classmethod
    def from_config(cls, items: Iterable[Mapping[str, Any]]) -> DisturbanceProfile:
        """Build from a list of mappings with DisturbanceSegment's field names."""
        segments = []
        for i, item in enumerate(items):
            try:
                segments.append(DisturbanceSegment(**item))
            except TypeError as err:
                raise ConfigError(f'disturbance segment {i}: {err}') from err
        return cls(segments)

    def __call__(self, t_s: float) -> float:
        """d_m(t) (m/s^2)."""
        total = 0.0
        for seg in self.segments:
            if seg.start_s <= t_s < seg.end_s:
                if seg.kind == 'step':
                    total += seg.amplitude_m_s2
                else:
                    total += seg.amplitude_m_s2 * math.sin(
                        seg.angular_frequency_rad_s * t_s + seg.phase_rad)
        return total

    def windows(self) -> list[tuple[float, float]]:
        """(start, end) of every segment, for shading figures."""
        return [(s.start_s, s.end_s) for s in self.segments]
