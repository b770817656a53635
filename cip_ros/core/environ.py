"""Environment variables set for a block and restored after it (ROS-free)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, MutableMapping
import contextlib
import os


@contextlib.contextmanager
def restored(environ: MutableMapping[str, str], names: Iterable[str]) -> Iterator[None]:
    """Restore ``names`` in ``environ`` after the block: their values, or their absence."""
    saved = {name: environ.get(name) for name in names}
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                environ.pop(name, None)
            else:
                environ[name] = value


@contextlib.contextmanager
def set_for(values: Mapping[str, str],
            environ: MutableMapping[str, str] = os.environ) -> Iterator[None]:
    """``values`` in ``environ`` for the block; what was there before, after it."""
    with restored(environ, values):
        environ.update(values)
        yield
