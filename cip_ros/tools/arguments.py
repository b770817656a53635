"""Command-line argument types and output-path checks shared by the tools.

Everything here is checked before any work starts: a bad number is refused by the argument
parser with the value and the limit; an output path that cannot be written is refused in
one line that names it and the problem, not after a long run.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
import math
from typing import Any

from cip_ros.core.config import ALL_SPECS, check_value
from cip_ros.core.errors import ConfigError

MAX_OFFLINE_DURATION_S = 600.0
"""Longest offline run ``simulate`` keeps: 600 s at 1 kHz is 0.6 M samples of 16 columns,
about 80 MB of trajectory."""
MAX_GRAPH_DURATION_S = 3600.0
"""Longest run ``experiment`` records: an hour at 1 kHz, about 3.6 GB of bag."""


def duration(limit_s: float) -> Callable[[str], float]:
    """An argparse type: a duration in seconds, finite, > 0 and at most ``limit_s``."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f'{text!r} is not a number of seconds') from err
        if not math.isfinite(value) or not 0.0 < value <= limit_s:
            raise argparse.ArgumentTypeError(f'{text} s must be finite, > 0 and at most '
                                             f'{limit_s:g} s')
        return value
    return parse


MAX_WORKERS = 256
"""Most local worker processes a tool starts."""


def workers(text: str) -> int:
    """An argparse type: a number of local worker processes, 1 to MAX_WORKERS."""
    try:
        value = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r} is not a whole number of processes') \
            from err
    if not 1 <= value <= MAX_WORKERS:
        raise argparse.ArgumentTypeError(f'{value} processes: must be 1 to {MAX_WORKERS}')
    return value


def finite(text: str) -> float:
    """An argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from err
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'{text} is not a finite number')
    return value


MAX_PERIOD_S = 86400.0
"""Longest time between progress lines (s): a day."""


def period(text: str) -> float:
    """An argparse type: seconds between progress lines, finite, > 0, at most a day."""
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number of seconds') from err
    if not math.isfinite(value) or not 0.0 < value <= MAX_PERIOD_S:
        raise argparse.ArgumentTypeError(f'{text} s must be finite, > 0 and at most '
                                         f'{MAX_PERIOD_S:g} s')
    return value


def whole(low: int, high: int) -> Callable[[str], int]:
    """An argparse type: a whole number from ``low`` to ``high``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f'{text!r} is not a whole number') from err
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f'{value} must be from {low} to {high}')
        return value
    return parse


MAX_SEED = 2**63 - 1
seed = whole(0, MAX_SEED)
"""An argparse type: a random seed, 0 to 2^63 - 1 (numpy takes no negative seed)."""


def parameter(name: str) -> Callable[[str], Any]:
    """An argparse type: a number for the configuration parameter ``name``, in its range."""
    spec = ALL_SPECS[name]

    def parse(text: str) -> Any:
        try:
            value = float(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f'{text!r} is not a number') from err
        try:
            return check_value(spec, value)
        except ConfigError as err:
            raise argparse.ArgumentTypeError(str(err)) from err
    return parse
