"""Stopping a command-line tool: SIGINT or SIGTERM ends it within a second, in one line.

The tools of cip_ros.tools.programs run their ``main`` under :func:`stoppable`. In every
phase of their work:

- the first SIGINT or SIGTERM raises :class:`Stopped` in the main thread, wherever the
  work is; the blocks it leaves clean up on the way out (an Engine ends its pool's
  processes, a device is disarmed, outputs not yet in place are removed); then the tool
  prints one line, ``NAME: stopped by SIGINT; WHAT IT LEAVES``, and exits with 128 + the
  signal's number (130, 143), the code a shell gives a process the signal ended;
- a second signal ends the process at once (the signal's default action);
- a watchdog ends it ``WATCHDOG_S`` after the first signal, with the same line and code,
  if the clean-up has not finished by then.

A stop is the normal end of a node and of ``virtual_rig`` (exit code 0, cip_ros.ros.spin);
for a tool it cuts the work short, hence a code that says so.

Outputs are written under temporary names beside their targets and renamed into place
together (:class:`Outputs`), a stop held for the renames: a stopped tool leaves each output
complete or as it was before, never half written.

Standard library only, as cip_ros.tools.programs, which runs the tools with it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import contextlib
from dataclasses import dataclass, field
import multiprocessing
import multiprocessing.util
import os
from pathlib import Path
import shutil
import signal
import sys
import threading
from types import FrameType
from typing import Any, NoReturn

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
STOP_LIMIT_S = 1.0
"""After SIGINT or SIGTERM, how long a tool may take to end (s)."""
WATCHDOG_S = 0.85
"""When the watchdog ends a tool whose clean-up is not over (s after the first signal):
before STOP_LIMIT_S, leaving the time the exit itself takes on a loaded machine."""


class Stopped(BaseException):
    """A stop signal, raised in the main thread where the work was.

    Not an Exception: no ``except Exception`` of the work takes it for an error.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@dataclass
class _Stop:
    """The state of this process's stop."""

    name: str = ''
    signum: int | None = None
    leaves: str | Callable[[], str] = 'nothing written'
    holding: int = 0
    raised: bool = False
    wakeups: int | None = None
    said: threading.Lock = field(default_factory=threading.Lock)


_STOP = _Stop()


def leaves(text: str | Callable[[], str]) -> None:
    """What a stop leaves from now on, said in its line (a callable: asked at the stop)."""
    _STOP.leaves = text


def stoppable(name: str, main: Callable[[], Any]) -> Any:
    """Run the tool ``name``'s ``main`` with the stop of this module; its exit code.

    A ``main`` that returns or raises after a stop signal ends as the stop: its line, its
    exit code (an exception on the way out, such as a writer cut short, is the stop's).
    """
    _STOP.name = name
    _watch_wakeups()
    for s in STOP_SIGNALS:
        signal.signal(s, _handler)
    try:
        code = main()
    except Stopped:
        pass
    except BaseException:
        if _STOP.signum is None:
            raise
    else:
        if _STOP.signum is None:
            return code
    _end()


def run_stopped() -> None:
    """A run that a stop signal ended under another handler (cip_ros.ros.spin's) stops too.

    In a process of an Engine's pool it ends that process (its parent, or Ctrl-C to the
    group, sent the signal). In the tool's process it raises :class:`Stopped` with the
    signal the wakeup pipe saw; it returns if none came.
    """
    if multiprocessing.parent_process() is not None:
        _flush()
        os._exit(128 + (_STOP.signum or signal.SIGINT))
    signum = _signal_seen() or _STOP.signum
    if signum is None:
        return
    if _STOP.signum is None:
        _begin(signum)
    _STOP.raised = True
    raise Stopped(signum)


@contextlib.contextmanager
def held() -> Iterator[None]:
    """A stop that comes in the block takes effect as it ends (renames that go together)."""
    _STOP.holding += 1
    try:
        yield
    finally:
        _STOP.holding -= 1
        if not _STOP.holding and _STOP.signum is not None and not _STOP.raised:
            _STOP.raised = True
            raise Stopped(_STOP.signum)


class Outputs:
    """Output files and folders written under temporary names, put in place together.

    :meth:`file` and :meth:`folder` give the path to write instead of a target, beside it
    (the same file system: a rename moves it). A block that ends normally renames every one
    into place, a stop held meanwhile (:func:`held`); a block that raises (a stop, an error)
    removes them. Each target is then complete, or as it was.
    """

    def __init__(self, written: str | Callable[[], str] | None = None) -> None:
        self._pairs: list[tuple[Path, Path]] = []
        self._written = written
        """What a stop leaves once they are in place (:func:`leaves`)."""

    def file(self, target: Path) -> Path:
        """Where to write the file ``target``."""
        return self._add(target)

    def folder(self, target: Path) -> Path:
        """A folder (made) to write ``target``'s files in; they join what ``target`` holds."""
        staging = self._add(target, inside=target.is_dir())
        staging.mkdir(parents=True)
        return staging

    def target(self, path: Path) -> Path:
        """Where the temporary ``path`` (of a folder of :meth:`folder`, or a file) goes."""
        for staging, target in self._pairs:
            if path == staging or staging in path.parents:
                return target / path.relative_to(staging)
        return path

    def _add(self, target: Path, inside: bool = False) -> Path:
        partial = f'.partial-{os.getpid()}'
        staging = target / partial if inside else target.with_name(f'.{target.name}{partial}')
        self._pairs.append((staging, target))
        return staging

    def __enter__(self) -> Outputs:
        return self

    def __exit__(self, kind: type[BaseException] | None, *rest: object) -> None:
        if kind is not None:
            self.discard()
            return
        try:
            with held():
                for staging, target in self._pairs:
                    _put(staging, target)
                if self._written is not None:
                    leaves(self._written)
        except BaseException:
            self.discard()
            raise

    def discard(self) -> None:
        """Remove what is not in place yet."""
        for staging, _ in self._pairs:
            if staging.is_dir() and not staging.is_symlink():
                shutil.rmtree(staging, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    staging.unlink()


def _put(staging: Path, target: Path) -> None:
    """Rename ``staging`` to ``target``; a folder's entries join an existing ``target``."""
    if not staging.is_dir() or not target.is_dir():
        os.replace(staging, target)
        return
    for entry in staging.iterdir():
        place = target / entry.name
        if place.is_dir() and not place.is_symlink():
            shutil.rmtree(place)
        os.replace(entry, place)
    staging.rmdir()


@contextlib.contextmanager
def folders_made(*paths: Path) -> Iterator[None]:
    """The folders of ``paths`` (and their parents) the block makes go again if it raises.

    Only those that did not exist before the block and are empty after it.
    """
    new: list[Path] = []
    for path in paths:
        for folder in (path.absolute(), *path.absolute().parents):
            if folder.exists() or folder in new:
                break
            new.append(folder)
    try:
        yield
    except BaseException:
        for folder in sorted(new, key=lambda p: len(p.parts), reverse=True):
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


@contextlib.contextmanager
def removed_if_stopped(path: Path) -> Iterator[None]:
    """``path`` (a folder the block makes) is removed if a stop ends the block.

    Only if it did not exist before the block.
    """
    existed = path.exists() or path.is_symlink()
    try:
        yield
    except BaseException:
        if _STOP.signum is None:
            raise
        if not existed:
            shutil.rmtree(path, ignore_errors=True)
        raise Stopped(_STOP.signum) from None  # whatever the stop made the block raise


def _handler(signum: int, frame: FrameType | None) -> None:
    if _STOP.signum is not None:
        _end_at_once(signum)
    _begin(signum)
    if not _STOP.holding:
        _STOP.raised = True
        raise Stopped(signum)


def _begin(signum: int) -> None:
    _STOP.signum = signum
    watchdog = threading.Timer(WATCHDOG_S, _end)
    watchdog.daemon = True
    watchdog.start()


def _end_at_once(signum: int) -> NoReturn:
    """A second signal: the pool's processes and this one end now."""
    _kill_children()
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)
    os._exit(128 + signum)  # not reached: the default action of SIGINT and SIGTERM ends it


def _end() -> NoReturn:
    """Say the stop's line, once, and end the process (no finalisation: see spin.end_process)."""
    signum = _STOP.signum or signal.SIGINT
    if _STOP.said.acquire(blocking=False):
        _kill_children()
        # The pool's semaphores, unlinked as at a normal exit: else the resource tracker
        # warns of them once this process is gone (no public API runs these finalisers).
        with contextlib.suppress(Exception):
            multiprocessing.util._run_finalizers(0)  # type: ignore[attr-defined]
        what = _STOP.leaves() if callable(_STOP.leaves) else _STOP.leaves
        _flush()
        print(f'{_STOP.name}: stopped by {signal.Signals(signum).name}; {what}',
              file=sys.stderr, flush=True)
        _flush()
        os._exit(128 + signum)
    threading.Event().wait()  # the other thread says it and ends the process
    raise AssertionError('not reached')


def _kill_children() -> None:
    """Processes this one started with multiprocessing (an Engine's pool) that still run."""
    with contextlib.suppress(Exception):
        for child in multiprocessing.active_children():
            child.kill()


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()


def _watch_wakeups() -> None:
    """Every signal's number into a pipe: the stop signal another handler took is known."""
    read, write = os.pipe()
    os.set_blocking(read, False)
    os.set_blocking(write, False)
    signal.set_wakeup_fd(write, warn_on_full_buffer=False)
    _STOP.wakeups = read


def _signal_seen() -> int | None:
    """The last stop signal the wakeup pipe holds, if any."""
    seen = None
    if _STOP.wakeups is None:
        return None
    with contextlib.suppress(BlockingIOError):
        while chunk := os.read(_STOP.wakeups, 512):
            seen = next((s for s in reversed(chunk) if s in STOP_SIGNALS), seen)
    return seen
