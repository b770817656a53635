"""Command-line argument types shared by the tools: checked before anything runs."""

from __future__ import annotations

import argparse
from collections.abc import Callable
import math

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
