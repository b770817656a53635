"""Command-line argument types and output-path checks shared by the tools.

Everything here is checked before any work starts: a bad number is refused by the argument
parser with the value and the limit; an output path that cannot be written is refused in
one line that names it and the problem, not after a long run.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
import math
import os
from pathlib import Path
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


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists."""
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path('.')


def _check_writable_folder(folder: Path, path: Path, what: str) -> None:
    if not folder.is_dir():
        raise ConfigError(f'{what} {path}: {folder} is a file, not a folder')
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f'{what} {path}: cannot write in {folder} (permission denied or a '
                          f'read-only file system)')


def check_output_folder(path: Path, what: str) -> None:
    """Raise ConfigError unless ``path`` is a folder that can be written, or can be made one.

    Folders that do not exist yet may be made with their parents; the nearest one that
    exists must be a writable folder.
    """
    try:
        if path.exists() and not path.is_dir():
            raise ConfigError(f'{what} {path} is a file, not a folder')
        _check_writable_folder(_nearest_existing(path.absolute()), path, what)
    except OSError as err:  # a folder on the way that cannot be looked into
        raise ConfigError(f'{what} {path}: {err.strerror or err}') from err


def make_output_folder(path: Path, what: str) -> Path:
    """:func:`check_output_folder`, then make the folder (and its parents); returns it."""
    check_output_folder(path, what)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f'cannot make {what} {path}: {err.strerror or err}') from err
    return path


def check_output_file(path: Path, what: str) -> None:
    """Raise ConfigError unless ``path`` can be written as a file (in a folder that exists)."""
    try:
        if path.is_dir():
            raise ConfigError(f'{what} {path} is a folder, not a file')
        parent = path.absolute().parent
        if not parent.exists():
            raise ConfigError(f'{what} {path}: the folder {parent} does not exist')
        _check_writable_folder(parent, path, what)
        if path.exists() and not os.access(path, os.W_OK):
            raise ConfigError(f'{what} {path} cannot be written (permission denied)')
    except OSError as err:
        raise ConfigError(f'{what} {path}: {err.strerror or err}') from err
