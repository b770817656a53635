"""What a sweep varies: grids of values and Monte Carlo distributions, parsed and expanded.

- a grid axis ``NAME=v1,v2,...`` (numbers or words) or ``NAME=start:stop:count`` (evenly
  spaced, both ends included); the grid is the product of its axes;
- a sampled parameter ``NAME=uniform:low:high``, ``loguniform:low:high``,
  ``normal:mean:std`` or ``integers:low:high`` (both ends included); ``samples`` draws
  from numpy's PCG64 with the sweep's seed, one set per grid point.

NAME is any parameter of docs/parameters.md (``alpha``, ``effects.drive_lag_s``), one entry
of an array (``q_diag[2]``) or an initial state entry (``initial.theta_rad``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import itertools
import math
from typing import Any

import numpy as np

from cip_ros.core.errors import ConfigError
from cip_ros.studies.engine import check_name

DISTRIBUTIONS = ('uniform', 'loguniform', 'normal', 'integers')


@dataclass(frozen=True)
class Axis:
    """One grid axis: a parameter and its values."""

    name: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Sampled:
    """One Monte Carlo parameter: a distribution and its two numbers."""

    name: str
    distribution: str
    a: float
    b: float

    def draw(self, rng: np.random.Generator, n: int) -> list[Any]:
        """``n`` values (ints for ``integers``)."""
        if self.distribution == 'uniform':
            return [float(v) for v in rng.uniform(self.a, self.b, n)]
        if self.distribution == 'loguniform':
            return [float(v) for v in np.exp(rng.uniform(math.log(self.a), math.log(self.b), n))]
        if self.distribution == 'normal':
            return [float(v) for v in rng.normal(self.a, self.b, n)]
        return [int(v) for v in rng.integers(int(self.a), int(self.b), n, endpoint=True)]


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise ConfigError(f'{what}: {text!r} is not a number') from err
    if not math.isfinite(value):
        raise ConfigError(f'{what}: {text!r} is not finite')
    return value


def _value(text: str, what: str) -> Any:
    try:
        value = float(text)
    except ValueError:
        return text
    if not math.isfinite(value):
        raise ConfigError(f'{what}: {text!r} is not finite')
    return int(value) if value.is_integer() and '.' not in text and 'e' not in text.lower() \
        else value


def _split(item: str, what: str) -> tuple[str, str]:
    name, sep, rest = item.partition('=')
    name = name.strip()
    if not sep or not name or not rest.strip():
        raise ConfigError(f'{what} {item!r} must look like NAME=VALUES')
    check_name(name)
    return name, rest.strip()


def parse_axis(item: str) -> Axis:
    """``alpha=0.3,0.5`` or ``k_sw=0.5:2:4`` as an Axis."""
    name, rest = _split(item, '--grid')
    what = f'--grid {name}'
    if ':' in rest:
        parts = rest.split(':')
        if len(parts) != 3:
            raise ConfigError(f'{what}: {rest!r} must be start:stop:count')
        start, stop = _number(parts[0], what), _number(parts[1], what)
        count = _number(parts[2], what)
        if not (count >= 1 and count.is_integer()):
            raise ConfigError(f'{what}: count {parts[2]!r} must be a whole number >= 1')
        values: tuple[Any, ...] = tuple(float(v) for v in np.linspace(start, stop, int(count)))
    else:
        values = tuple(_value(v.strip(), what) for v in rest.split(',') if v.strip())
    if not values:
        raise ConfigError(f'{what}: no values')
    return Axis(name, values)


def parse_sampled(item: str) -> Sampled:
    """``effects.drive_lag_s=uniform:0:0.02`` as a Sampled parameter."""
    name, rest = _split(item, '--sample')
    what = f'--sample {name}'
    parts = rest.split(':')
    if len(parts) != 3 or parts[0] not in DISTRIBUTIONS:
        raise ConfigError(f'{what}: {rest!r} must be one of '
                          f'{", ".join(d + ":A:B" for d in DISTRIBUTIONS)}')
    kind, a, b = parts[0], _number(parts[1], what), _number(parts[2], what)
    if kind in ('uniform', 'loguniform', 'integers') and not a <= b:
        raise ConfigError(f'{what}: low {a:g} must not exceed high {b:g}')
    if kind == 'loguniform' and not a > 0.0:
        raise ConfigError(f'{what}: loguniform needs low > 0, not {a:g}')
    if kind == 'normal' and not b >= 0.0:
        raise ConfigError(f'{what}: the std {b:g} must be >= 0')
    return Sampled(name, kind, a, b)


def expand(axes: Sequence[Axis], sampled: Sequence[Sampled], samples: int,
           seed: int) -> list[tuple[tuple[str, Any], ...]]:
    """Every run's overrides: the grid's product, times ``samples`` draws if any are sampled."""
    names = [a.name for a in axes] + [s.name for s in sampled]
    if len(set(names)) != len(names):
        raise ConfigError(f'a parameter is swept twice: {", ".join(names)}')
    points = list(itertools.product(*(a.values for a in axes))) or [()]
    if not sampled:
        return [tuple(zip((a.name for a in axes), p, strict=True)) for p in points]
    if samples < 1:
        raise ConfigError(f'--samples {samples} must be at least 1 with --sample')
    rng = np.random.Generator(np.random.PCG64(seed))
    out = []
    for point in points:
        draws = [s.draw(rng, samples) for s in sampled]
        for i in range(samples):
            out.append(tuple(zip((a.name for a in axes), point, strict=True))
                       + tuple((s.name, d[i]) for s, d in zip(sampled, draws, strict=True)))
    return out
