"""Helpers of the rig tests: virtual devices on ptys of their own, their traces, executables.

- :class:`ThreadRig`: the virtual device's loop in a thread of the test process; its state
  is read directly. It shares the test process's interpreter lock, so its ticks run late
  while the process is busy: for tests that need no timing (refusals, the session's
  rules with generous timeouts).
- :class:`ProcessRig`: ``virtual_rig`` as a process of its own, as a user runs it, with
  ``--trace``: what the device did is read from the trace (``cip_ros.device.trace``).
  :func:`start_rigs` starts several at once (each import takes seconds on a loaded
  machine).
- :func:`command_line`: an executable of the package: its console script when installed,
  else ``python -m`` its module (rig_bridge and rig_graph before setup.py names them).

Priority: when this user may raise priorities (root), the virtual device runs at
``chrt -f DEVICE_RT_PRIORITY`` (a rig's device is a microcontroller: nothing else runs on
it, its ticks are never late) and the host's processes (the bridge, the loop) at
``nice -n HOST_NICE``; where the machine allows real-time scheduling the host's graphs
also get their own real-time set-up, ``realtime.priority`` = ``LOOP_RT_PRIORITY``
(:func:`realtime_parameters`), below the device's, as a user turns it on. Otherwise
they run at the normal priority, and a test that then starves says so (``NO_REAL_TIME``).
On a machine shared with other work the 1 kHz loop over the pty
otherwise waits for the CPU for milliseconds at a time, and the device, which does not
wait, holds stale rates and stops the cart on its timeout. The graph tests' figures are
read on the device's clock either way.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import threading
import time

from cip_ros.core.config import Config
from cip_ros.core.records import PlantState
from cip_ros.core.scheduling import real_time_allowed
from cip_ros.device.trace import TraceFollower, TraceRow
from cip_ros.device.virtual import DeviceCore, Faults, Reported, VirtualRig

STEPS_PER_M = 80_000
PAPER_START = PlantState(0.036, 0.0, 0.124, 0.0)
"""The paper's initial state x(t0) = [0.036 0 0.124 0] (Tables II-III)."""
REPORTED = Reported(80_000, 1024, STEPS_PER_M)
NO_FAULTS = Faults()
HOST_NICE = -10
"""The ``nice`` value of the host's processes, when it may be raised."""
DEVICE_RT_PRIORITY = 20
"""The SCHED_FIFO priority of the virtual device, when it may be raised (it sleeps
between ticks: at most a few per cent of a core)."""
LOOP_RT_PRIORITY = 10
"""``realtime.priority`` of the host's graphs where the machine allows real time."""
NO_REAL_TIME = ('this machine refuses SCHED_FIFO to the tests (no CAP_SYS_NICE, RLIMIT_RTPRIO '
                '0; docs/realtime.md says how to grant it), so the loop runs at the normal '
                'priority and a busy machine starves it')
"""The reason a timing test gives when it starved without real-time scheduling."""
MODULES = {'rig_bridge': 'cip_ros.nodes.rig_bridge', 'rig_graph': 'cip_ros.nodes.rig_graph',
           'virtual_rig': 'cip_ros.tools.virtual_rig'}


class ThreadRig:
    """The virtual device's loop in a thread of this process, on its own pty."""

    def __init__(self, initial: PlantState = PAPER_START, *, reported: Reported = REPORTED,
                 hold: bool = True, faults: Faults = NO_FAULTS, **core: object) -> None:
        self.core = DeviceCore(Config(), initial, reported, **core)  # type: ignore[arg-type]
        if hold:
            self.core.hold()
        self.rig = VirtualRig(self.core, faults, seed=1)
        self.path = self.rig.slave_path
        self.thread = threading.Thread(target=self.rig.run, daemon=True)
        self.thread.start()
        self.closed = False

    def close(self) -> None:
        """Stop the loop and close the pty once (the host sees the device vanish)."""
        self.rig.stop_requested = True
        self.thread.join(timeout=5)
        if not self.closed:  # a file descriptor is closed once: its number is reused
            self.closed = True
            self.rig.close()


class ProcessRig:
    """``virtual_rig --trace`` as a process; started by :func:`start_rigs`."""

    def __init__(self, folder: Path, name: str, args: Sequence[str]) -> None:
        self.name = name
        self.trace_path = folder / f'{name}.csv'
        self.log_path = folder / f'{name}.log'
        self._log = self.log_path.open('w')
        self.proc = subprocess.Popen(
            [*device_priority(), sys.executable, '-m', MODULES['virtual_rig'], '--trace',
             str(self.trace_path), *args], stdout=subprocess.PIPE, stderr=self._log, text=True)
        self.path = ''
        self.trace = TraceFollower(self.trace_path)
        self.rows: list[TraceRow] = []
        """Every row read so far (a test's runs are seconds long: this stays small)."""

    def wait_for_path(self) -> str:
        """The pty path the device printed (AssertionError if it exited instead)."""
        assert self.proc.stdout is not None
        self.path = self.proc.stdout.readline().strip()
        assert self.path, f'virtual_rig {self.name} printed no path: ' \
                          f'{self.log_path.read_text()}'
        return self.path

    def read(self) -> list[TraceRow]:
        """The rows written since the last call (also appended to ``rows``)."""
        new = self.trace.new_rows()
        self.rows.extend(new)
        return new

    def last(self) -> TraceRow:
        """The newest row (waits for the first)."""
        self.read()
        deadline = time.monotonic() + 10.0
        while self.trace.last is None:
            assert time.monotonic() < deadline, f'no trace from virtual_rig {self.name}'
            time.sleep(0.01)
            self.read()
        return self.trace.last

    def wait(self, condition: Callable[[TraceRow], bool], timeout_s: float, what: str,
             spin: Callable[[], object] | None = None) -> TraceRow:
        """The first new row for which ``condition`` holds (``spin`` between reads)."""
        deadline = time.monotonic() + timeout_s
        while True:
            for row in self.read():
                if condition(row):
                    return row
            assert time.monotonic() < deadline, f'{what}: not within {timeout_s} s ' \
                                                f'(last row {self.trace.last})'
            if spin is not None:
                spin()
            else:
                time.sleep(0.01)

    def signal(self, signum: int) -> None:
        """Send a signal (SIGUSR1: the hand sets the pendulum to its initial angle)."""
        self.proc.send_signal(signum)

    def close(self) -> None:
        """SIGINT and wait (the pty closes with the process)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log.close()


def start_rigs(folder: Path, rigs: Mapping[str, Sequence[str]]) -> dict[str, ProcessRig]:
    """Start the named virtual devices at once; return them once each printed its path."""
    started = {name: ProcessRig(folder, name, args) for name, args in rigs.items()}
    for rig in started.values():
        rig.wait_for_path()
    return started


def prioritized() -> list[str]:
    """``nice -n HOST_NICE`` when this user may raise a priority, else nothing."""
    return ['nice', '-n', str(HOST_NICE)] if os.geteuid() == 0 else []


def device_priority() -> list[str]:
    """``chrt -f DEVICE_RT_PRIORITY`` when this user may use it, else :func:`prioritized`."""
    if os.geteuid() == 0 and shutil.which('chrt') is not None:
        return ['chrt', '-f', str(DEVICE_RT_PRIORITY)]
    return prioritized()


def realtime_parameters() -> dict[str, int]:
    """The real-time set-up of a host's graph: on where this machine allows it."""
    return {'realtime.priority': LOOP_RT_PRIORITY} if real_time_allowed() else {}


def realtime_args() -> list[str]:
    """:func:`realtime_parameters` as ``-p name:=value`` arguments."""
    return [a for k, v in realtime_parameters().items() for a in ('-p', f'{k}:={v}')]


def command_line(executable: str) -> list[str]:
    """How to run one of the package's executables from this venv, at the rig's priority."""
    script = Path(sys.executable).parent / executable
    if script.exists():
        return [*prioritized(), str(script)]
    return [*prioritized(), sys.executable, '-m', MODULES[executable]]
