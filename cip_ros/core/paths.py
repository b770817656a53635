"""Output paths checked before any work starts (ROS-free).

A tool that would write a report, a bag or a configuration after minutes of work checks
first that it can: one line naming the path and the problem (a file where a folder is
wanted, a folder that cannot be made, no write permission, a read-only file system).
"""

from __future__ import annotations

import os
from pathlib import Path

from cip_ros.core.errors import ConfigError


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
