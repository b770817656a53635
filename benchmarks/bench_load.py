"""The loop on a busy machine: quiet vs the standard load, real-time set-up off vs on.

    .venv/bin/python benchmarks/bench_load.py [--runs 5] [--seconds 60]
        [--graphs composed five rig] [--loads quiet loaded] [--rt off on]
        [--priority 50] [--floor] [--keep DIR]

Conditions are graph x load x rt, each run ``--runs`` times (the conditions take turns,
so a change of the machine's other work is spread over all of them):

- graph ``composed``: ``sim_graph -p mode:=realtime -p sim.duration_s:=SECONDS`` as a
  subprocess; ``five``: plant_sim and the four loop nodes, each its own process, as
  bench_graph.five_processes (the launch file) starts them; ``rig``: ``rig_graph``
  against ``virtual_rig --hold --trace``, the device always at ``chrt -f 70`` (above the
  host, as a microcontroller would be), its trace on /dev/shm (a device has no disk);
- load ``quiet`` or ``loaded``: the standard load (cip_ros.testing.load: one busy process
  per core, an fsync'd disk writer, 256 MB of memory churn), started 1 s before the
  graph and running until the graph has stopped;
- rt ``off`` or ``on``: ``-p realtime.priority:=P`` (``--priority``, default 50) for every
  process of the graph (sim) or for rig_graph (the host).

Figures of a run:

- sim graphs, from the plant's closing line (the whole run, 1 cycle = 1 ms): the share of
  cycles that applied a new command, end-to-end latency median / p99 / max (encoder
  sample stamp -> stepper command at the plant), the gaps (missed cycles in a row) of
  >= 5 and >= 20 cycles;
- the rig, from the device's own trace over SECONDS from 0.5 s after the first applied
  COMMAND (as bench_rig.run): the share of ARMED ticks that applied a new COMMAND (and
  the share of the window's ticks the device was ARMED), the latency ``command_rx_us``
  - ``t_us`` of the STATE it answers, the runs of >= 5 and >= 20 ARMED ticks without a
  new COMMAND, the device's late ticks;
- device timeouts: for the rig, the device's command timeouts (its COMMAND_TIMEOUT
  fault bit rising; it then ramps the cart to rest) from the first applied COMMAND to the
  end of the window, with the times it left ARMED; for a sim graph, the stepper driver's
  ``no valid command for`` warnings logged before the plant's closing line (those after
  it are the normal end of a run);
- controller trips (``tripped:``) logged before the end (the closing line, or the end of
  the rig's window);
- balanced: the controller armed and did not trip before the end (sim: a fall trips it,
  ``pendulum fell``), and for the rig |theta| of the trace never above 0.5 rad from the
  first applied COMMAND to the end of the window;
- CPU cores of the graph's processes (``/proc``): sim from 0.5 s after the controller
  armed to the closing line, the rig over its window (virtual_rig beside it).

Each run prints its line and the real-time set-up each process logged (or what the
system refused); then the medians per condition over the runs that did not fail, with
the targets beside the loaded / rt-on rows: applied >= 99.5 %, p99 <= 2 ms, no device or
stepper-driver timeout in any run, every run balanced. ``--floor`` also runs
bench_ring_floor's five-process ring of do-nothing nodes, quiet and loaded, printed
beside the five-process rows. Each run has its own ROS_DOMAIN_ID (150..199, held by this
process); a run that fails is reported as failed, and every process it started is stopped
(SIGINT, SIGKILL after 20 s).
"""

from __future__ import annotations

import argparse
from collections import deque
from collections.abc import Callable, Iterable, Sequence
import contextlib
import itertools
import math
import os
from pathlib import Path
import re
import select
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

from bench_graph import five_commands, proc_cpu_s

from cip_ros.core.stats import LatencyHistogram
from cip_ros.device.protocol import DeviceMode, Fault, Status
from cip_ros.device.trace import TraceFollower, TraceRow
from cip_ros.ros.domains import reserve_domain
from cip_ros.sim.cycles import GAP_COUNTS
from cip_ros.testing.load import StandardLoad

ROOT = Path(__file__).resolve().parents[1]
PARAMS = str(ROOT / 'config' / 'cip_ros.yaml')
BIN = Path(sys.executable).parent
DOMAINS = (150, 50)
"""ROS_DOMAIN_IDs of the runs: first, count."""
DEVICE_PRIORITY = 70
"""virtual_rig's SCHED_FIFO priority (above any host's)."""
START_LIMIT_S = 120.0
"""How long a graph may take to start its loop."""
STOP_LIMIT_S = 20.0
"""How long a process may take to end after SIGINT before it is killed."""
CATCH_TICKS = 500
"""Ticks after the first applied COMMAND before the rig's window (the catch of the tilt)."""
LOAD_SETTLE_S = 1.0
FALL_RAD = 0.5
TARGETS = {'applied': 0.995, 'p99_ms': 2.0}
LOG_LINE = re.compile(r'^\[(?P<level>[A-Z]+)\] \[(?P<t>\d+(?:\.\d+)?)\] '
                      r'\[(?P<logger>[^\]]+)\]: (?P<text>.*)$')
PLANT_LINE = re.compile(
    r'finished \d+ samples: (?P<applied>\d+) commands applied, (?P<missed>\d+) missed'
    r'.*?latency median (?P<median>\S+) ms, p99 (?P<p99>\S+) ms, max (?P<max>\S+) ms'
    r'(?:.*?longest gap (?P<longest>\d+) cycles, (?P<gaps>[^;]*))?')
GAP_PART = re.compile(r'(\d+) of >= (\d+)')


class RunFailedError(Exception):
    """A run that could not give its figures (why, in one line)."""


# -- processes and their logs ---------------------------------------------------------------

def stop(procs: Iterable[subprocess.Popen[Any]], limit_s: float = STOP_LIMIT_S) -> list[str]:
    """SIGINT each process still running, SIGKILL those not ended within ``limit_s``.

    Returns the command names of the processes that had to be killed.
    """
    procs = list(procs)
    for proc in procs:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + limit_s
    killed = []
    for proc in procs:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            killed.append(command_name(proc))
            proc.kill()
            proc.wait()
    return killed


def command_name(proc: subprocess.Popen[Any]) -> str:
    """The program a process runs (the module of ``python -m``)."""
    args = [str(a) for a in proc.args] if isinstance(proc.args, (list, tuple)) \
        else [str(proc.args)]
    if '-m' in args:
        return args[args.index('-m') + 1].rsplit('.', 1)[-1]
    return Path(next((a for a in args if not a.startswith('-') and a != 'chrt'
                      and not a.isdigit()), args[0])).name


def scheduling(pid: int) -> str:
    """The scheduling class and priority of process ``pid``, e.g. ``SCHED_FIFO 70``."""
    names = {os.SCHED_OTHER: 'SCHED_OTHER', os.SCHED_FIFO: 'SCHED_FIFO',
             os.SCHED_RR: 'SCHED_RR'}
    try:
        policy = os.sched_getscheduler(pid)
        return f'{names.get(policy, str(policy))} {os.sched_getparam(pid).sched_priority}'
    except OSError as err:
        return f'unknown ({err.strerror})'


def start_device(trace: Path, log: Path, wait_s: float = 30.0
                 ) -> tuple[subprocess.Popen[str], str]:
    """``virtual_rig --hold --trace`` at ``chrt -f 70``; the process and its port.

    RunFailedError (the process stopped) when it prints no port within ``wait_s``.
    """
    with log.open('wb') as err:
        device = subprocess.Popen(['chrt', '-f', str(DEVICE_PRIORITY), sys.executable, '-m',
                                   'cip_ros.tools.virtual_rig', '--hold', '--trace', str(trace)],
                                  stdout=subprocess.PIPE, stderr=err, text=True)
    assert device.stdout is not None
    ready, _, _ = select.select([device.stdout], [], [], wait_s)
    port = device.stdout.readline().strip() if ready else ''
    if not port:
        stop([device])
        raise RunFailedError(f'virtual_rig printed no port (exit code {device.returncode}): '
                             f'{tail_text(log)}')
    return device, port


def rig_host_command(port: str, priority: int, record_bag: Path | None = None) -> list[str]:
    """The rig_graph command line: the package's parameters, the port, the set-up."""
    return [str(BIN / 'rig_graph'), *(['--record'] if record_bag else []), '--ros-args',
            '--params-file', PARAMS, '-p', f'rig.port:={port}',
            *(['-p', f'realtime.priority:={priority}'] if priority else []),
            *(['-p', f'recorder.bag_path:={record_bag}'] if record_bag else [])]


def ros_env(domain: int) -> dict[str, str]:
    """The environment of a graph process on ``domain``."""
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')


def tail_text(path: Path, lines: int = 3) -> str:
    """The last lines of a log, on one line."""
    try:
        text = path.read_text(errors='replace').strip().splitlines()
    except OSError:
        return '(no log)'
    return ' | '.join(text[-lines:]) or '(empty log)'


def trace_folder() -> Path:
    """Where the device writes its trace: memory (/dev/shm), not the loaded disk."""
    shm = Path('/dev/shm')
    return shm if shm.is_dir() and os.access(shm, os.W_OK) else Path(tempfile.gettempdir())


class LogFollower:
    """The complete lines a running process has added to its log since the last call."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.position = 0

    def new_lines(self) -> list[str]:
        """Lines completed since the last call (none while the file is missing)."""
        try:
            with self.path.open('rb') as handle:
                handle.seek(self.position)
                data = handle.read()
        except FileNotFoundError:
            return []
        cut = data.rfind(b'\n') + 1
        self.position += cut
        return data[:cut].decode(errors='replace').splitlines()


class LogEvents:
    """What a graph's logs say, counted as the lines come (only a few lines are kept).

    Times are the log lines' own stamps (the wall clock), so the lines of several
    processes can be put in order.
    """

    def __init__(self) -> None:
        self.timeouts: list[float] = []
        """Stamps of the stepper driver's ``no valid command for`` warnings."""
        self.trips: list[float] = []
        """Stamps of the controller's ``tripped:`` errors."""
        self.falls: list[float] = []
        """Stamps of lines that say ``pendulum fell``."""
        self.armed: float | None = None
        self.finished: tuple[float, str] | None = None
        """The plant's closing line and its stamp."""
        self.setup: list[str] = []
        """``process: text`` of each real-time set-up line (or refusal)."""
        self.errors: deque[str] = deque(maxlen=4)
        """The last ERROR / FATAL lines."""

    def feed(self, process: str, lines: Iterable[str]) -> None:
        """Take the new lines of ``process``'s log."""
        for line in lines:
            m = LOG_LINE.match(line)
            if m is None:
                if line.startswith(('[FATAL]', '[ERROR]', 'Traceback')):
                    self.errors.append(f'{process}: {line}')
                continue
            level, stamp, logger, text = (m.group('level'), float(m.group('t')),
                                          m.group('logger'), m.group('text'))
            if level in ('ERROR', 'FATAL'):
                self.errors.append(f'{process}: {text}')
            if logger == 'cip_ros.realtime':
                self.setup.append(f'{process}: {text}')
            elif text.startswith('no valid command for') and logger.endswith('stepper_driver'):
                self.timeouts.append(stamp)
            elif text.startswith('tripped:'):
                self.trips.append(stamp)
            elif text.startswith('armed on the first state estimate') and self.armed is None:
                self.armed = stamp
            elif text.startswith('finished ') and logger.endswith('plant_sim'):
                self.finished = (stamp, text)
            if 'pendulum fell' in text:
                self.falls.append(stamp)

    def why(self) -> str:
        """The last error lines, for a failure's message."""
        return ' | '.join(self.errors) if self.errors else 'no error logged'


def before(stamps: Sequence[float], end: float) -> int:
    """How many of ``stamps`` lie before ``end``."""
    return sum(1 for t in stamps if t < end)


# -- the device trace, aggregated on the fly ---------------------------------------------

class TraceStats:
    """A rig run's device trace, aggregated row by row (no row is kept).

    Phases follow the device's ticks: ``pre`` until the first applied COMMAND, ``catch``
    for ``catch_ticks``, then ``window`` for ``window_ticks`` (None: no end), then
    ``done`` (later rows are ignored). Over the window: ARMED ticks, applied COMMANDs, their
    latency at the device, gaps (ARMED ticks in a row without a new COMMAND), late ticks.
    From the first applied COMMAND on: the device's command timeouts (COMMAND_TIMEOUT
    rising), the times it left ARMED, the largest |theta|.
    """

    def __init__(self, window_ticks: int | None, catch_ticks: int = CATCH_TICKS) -> None:
        self.window_ticks = window_ticks
        self.catch_ticks = catch_ticks
        self.phase = 'pre'
        self.first_applied_tick: int | None = None
        self.window_start: int | None = None
        self.window_end: int | None = None
        self.last_tick: int | None = None
        self.ticks = self.armed = self.applied = self.late = 0
        self.latency = LatencyHistogram()
        self.gap = self.longest_gap = 0
        self.gaps = dict.fromkeys(GAP_COUNTS, 0)
        self.timeouts = self.disarms = 0
        self.max_theta = 0.0
        self._faults = 0
        self._mode = -1

    def feed(self, rows: Iterable[TraceRow]) -> None:
        """Take the trace's new rows."""
        for row in rows:
            self._row(row)

    def _row(self, r: TraceRow) -> None:
        if self.phase == 'done':
            return
        self.last_tick = r.tick
        if self.phase == 'pre':
            if not r.status & Status.COMMAND_APPLIED:
                self._faults, self._mode = r.faults, r.mode
                return
            self.first_applied_tick = r.tick
            self.window_start = r.tick + self.catch_ticks
            self.phase = 'catch'
        if self.phase == 'catch' and self.window_start is not None \
                and r.tick >= self.window_start:
            self.phase = 'window'
            if self.window_ticks is not None:
                self.window_end = self.window_start + self.window_ticks
        if self.window_end is not None and r.tick >= self.window_end:
            self.phase = 'done'
            return
        theta = abs(r.theta_rad)
        if not theta <= self.max_theta:  # NaN counts as a fall
            self.max_theta = theta if theta == theta else math.inf
        if r.faults & Fault.COMMAND_TIMEOUT and not self._faults & Fault.COMMAND_TIMEOUT:
            self.timeouts += 1
        if self._mode == DeviceMode.ARMED and r.mode != DeviceMode.ARMED:
            self.disarms += 1
        self._faults, self._mode = r.faults, r.mode
        if self.phase != 'window':
            return
        self.ticks += 1
        if r.status & Status.LATE_TICK:
            self.late += 1
        if r.mode != DeviceMode.ARMED:
            self.gap = 0
            return
        self.armed += 1
        if r.status & Status.COMMAND_APPLIED:
            self.applied += 1
            self.gap = 0
            if r.command_state_t_us:
                us = (r.command_rx_us - r.command_state_t_us + (1 << 31)) % (1 << 32) - (1 << 31)
                self.latency.add(us * 1000)
            return
        self.gap += 1
        self.longest_gap = max(self.longest_gap, self.gap)
        for length in GAP_COUNTS:
            if self.gap == length:
                self.gaps[length] += 1

    def figures(self) -> dict[str, float]:
        """The window's figures (fractions, ms, counts)."""
        median, p99 = (v * 1e-6 for v in self.latency.percentiles_ns(50.0, 99.0))
        return {'applied': self.applied / self.armed if self.armed else math.nan,
                'median_ms': median, 'p99_ms': p99,
                'max_ms': self.latency.largest_ns * 1e-6 if self.latency.count else math.nan,
                f'gaps{GAP_COUNTS[0]}': self.gaps[GAP_COUNTS[0]],
                f'gaps{GAP_COUNTS[1]}': self.gaps[GAP_COUNTS[1]],
                'longest_gap': self.longest_gap, 'timeouts': self.timeouts,
                'disarms': self.disarms, 'max_theta': self.max_theta,
                'late_ticks': self.late / self.ticks if self.ticks else math.nan,
                'armed_share': self.armed / self.ticks if self.ticks else math.nan,
                'armed_ticks': self.armed}


# -- the runs -------------------------------------------------------------------------------

def sim_commands(graph: str, seconds: float, priority: int) -> dict[str, list[str]]:
    """Process name -> command line of a sim graph, in the order to start them."""
    if graph == 'five':
        return five_commands(seconds, {'realtime.priority': priority} if priority else None)
    return {'sim_graph': [str(BIN / 'sim_graph'), '--ros-args', '--params-file', PARAMS,
                          '-p', 'mode:=realtime', '-p', f'sim.duration_s:={seconds:g}',
                          *(['-p', f'realtime.priority:={priority}'] if priority else [])]}


def plant_figures(line: str) -> dict[str, float]:
    """Applied share, latency (ms) and gaps from the plant's closing line."""
    m = PLANT_LINE.search(line)
    if m is None:
        raise RunFailedError(f'the closing line has an unknown shape: {line}')
    applied, missed = int(m.group('applied')), int(m.group('missed'))
    gaps = {int(n): int(c) for c, n in GAP_PART.findall(m.group('gaps') or '')}
    return {'applied': applied / (applied + missed) if applied + missed else math.nan,
            'median_ms': float(m.group('median')), 'p99_ms': float(m.group('p99')),
            'max_ms': float(m.group('max')),
            **{f'gaps{n}': gaps.get(n, math.nan) for n in GAP_COUNTS},
            'longest_gap': float(m.group('longest')) if m.group('longest') else math.nan}


def run_sim(graph: str, seconds: float, domain: int, folder: Path,
            priority: int) -> dict[str, Any]:
    """One real-time sim run (``composed`` or ``five``); figures from the plant and logs."""
    commands = sim_commands(graph, seconds, priority)
    plant = 'plant_sim' if graph == 'five' else 'sim_graph'
    env = ros_env(domain)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    followers = {name: LogFollower(folder / f'{name}.log') for name in commands}
    events = LogEvents()
    out: dict[str, Any] = {}

    def poll() -> None:
        for name, follower in followers.items():
            events.feed(name, follower.new_lines())

    def ended(name: str) -> bool:
        return procs[name].poll() is not None

    try:
        for name, command in commands.items():
            with followers[name].path.open('wb') as log:
                procs[name] = subprocess.Popen(command, env=env, stdout=log,
                                               stderr=subprocess.STDOUT)
        pids = [p.pid for p in procs.values()]
        deadline = time.monotonic() + START_LIMIT_S
        while events.armed is None and events.finished is None:
            time.sleep(0.1)
            poll()
            gone = [n for n in procs if ended(n)]
            if gone and events.armed is None:
                raise RunFailedError(f'{gone[0]} exited with code {procs[gone[0]].returncode} '
                                     f'before the controller armed: {events.why()}')
            if time.monotonic() > deadline:
                raise RunFailedError(f'the controller did not arm within {START_LIMIT_S:g} s: '
                                     f'{events.why()}')
        time.sleep(0.5)
        first = last = (proc_cpu_s(pids), time.monotonic())
        deadline = time.monotonic() + seconds + 60.0
        while events.finished is None:
            time.sleep(0.25)
            try:
                sample: tuple[float, float] | None = (proc_cpu_s(pids), time.monotonic())
            except (FileNotFoundError, ProcessLookupError):
                sample = None
            poll()
            if events.finished is not None:
                break
            if sample is not None:
                last = sample
            early = [n for n in procs if n != plant and ended(n)]
            if ended(plant) or early:
                poll()
                if events.finished is None:
                    name = plant if ended(plant) else early[0]
                    raise RunFailedError(f'{name} exited with code {procs[name].returncode} '
                                         f'before the closing line: {events.why()}')
            if time.monotonic() > deadline:
                raise RunFailedError(f'no closing line {seconds + 60:g} s after the start')
        out['cores'] = (last[0] - first[0]) / (last[1] - first[1]) \
            if last[1] > first[1] else math.nan
        with contextlib.suppress(subprocess.TimeoutExpired):
            procs[plant].wait(timeout=STOP_LIMIT_S)  # it ends by itself after its line
    finally:
        out['killed'] = stop(procs.values())
        poll()
    out['nonzero_exits'] = [n for n, p in procs.items() if p.returncode not in (0, None)
                            and n not in out['killed']]
    assert events.finished is not None
    end, line = events.finished
    out.update(plant_figures(line))
    out['timeouts'] = before(events.timeouts, end)
    out['trips'] = before(events.trips, end)
    out['balanced'] = events.armed is not None and events.armed < end and \
        out['trips'] == 0 and before(events.falls, end) == 0
    out['setup'] = events.setup
    return out


def run_rig(seconds: float, domain: int, folder: Path, priority: int,
            keep: bool) -> dict[str, Any]:
    """One rig run: rig_graph against virtual_rig; figures from the device's trace."""
    trace = trace_folder() / f'cip_bench_load_{os.getpid()}_{domain}.csv'
    host_log = folder / 'rig_graph.log'
    stats = TraceStats(int(round(seconds * 1000)))
    reader = TraceFollower(trace)
    logs = LogFollower(host_log)
    events = LogEvents()
    procs: list[subprocess.Popen[Any]] = []
    out: dict[str, Any] = {}

    def poll(host: subprocess.Popen[bytes], device: subprocess.Popen[str]) -> None:
        stats.feed(reader.new_rows())
        events.feed('rig_graph', logs.new_lines())
        for proc in (host, device):
            if proc.poll() is not None:
                events.feed('rig_graph', logs.new_lines())
                raise RunFailedError(f'{command_name(proc)} exited with code {proc.returncode} '
                                     f'in phase {stats.phase}: {events.why()}')

    try:
        device, port = start_device(trace, folder / 'virtual_rig.log')
        procs.append(device)
        with host_log.open('wb') as log:
            host = subprocess.Popen(rig_host_command(port, priority), env=ros_env(domain),
                                    stdout=log, stderr=subprocess.STDOUT)
        procs.insert(0, host)
        device_scheduling = scheduling(device.pid)
        deadline = time.monotonic() + START_LIMIT_S
        while stats.phase == 'pre':
            time.sleep(0.2)
            poll(host, device)
            if time.monotonic() > deadline:
                raise RunFailedError(f'no COMMAND applied within {START_LIMIT_S:g} s: '
                                     f'{events.why()}')
        while stats.phase == 'catch':
            time.sleep(0.05)
            poll(host, device)
        cpu0, rig_cpu0, t0 = proc_cpu_s([host.pid]), proc_cpu_s([device.pid]), time.monotonic()
        deadline = t0 + seconds + 30.0
        while stats.phase == 'window':
            near = stats.window_end is not None and stats.last_tick is not None and \
                stats.window_end - stats.last_tick < 600
            time.sleep(0.05 if near else 0.5)
            poll(host, device)
            if time.monotonic() > deadline:
                raise RunFailedError(f'the window of {seconds:g} s of ticks did not end within '
                                     f'{seconds + 30:g} s')
        cpu1, rig_cpu1, t1 = proc_cpu_s([host.pid]), proc_cpu_s([device.pid]), time.monotonic()
        end = time.time()
    finally:
        out['killed'] = stop(procs[:1]) + stop(procs[1:])
        events.feed('rig_graph', logs.new_lines())
        if keep and trace.exists():
            shutil.move(str(trace), str(folder / 'trace.csv'))
        else:
            trace.unlink(missing_ok=True)
    out.update(stats.figures())
    out['nonzero_exits'] = [command_name(p) for p in procs if p.returncode not in (0, None)
                            and command_name(p) not in out['killed']]
    out['cores'] = (cpu1 - cpu0) / (t1 - t0)
    out['device_cores'] = (rig_cpu1 - rig_cpu0) / (t1 - t0)
    out['trips'] = before(events.trips, end)
    out['balanced'] = out['trips'] == 0 and out['max_theta'] <= FALL_RAD
    out['setup'] = [*events.setup, f'virtual_rig: {device_scheduling}']
    return out


def run_floor(seconds: float, domain: int) -> dict[str, Any]:
    """bench_ring_floor's five-process ring of do-nothing nodes on ``domain``."""
    import bench_ring_floor  # rclpy in this process only for the floor

    saved = os.environ.get('ROS_DOMAIN_ID')
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    try:
        r = bench_ring_floor.run_processes(seconds)
    finally:
        if saved is None:
            os.environ.pop('ROS_DOMAIN_ID', None)
        else:
            os.environ['ROS_DOMAIN_ID'] = saved
    return {'applied': r['applied'], 'median_ms': r['latency_median_ms'],
            'p99_ms': r['latency_p99_ms'], 'cores': r['cpu_cores']}


def loaded(load: str, folder: Path, run: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """``run()`` quiet, or beside the standard load started LOAD_SETTLE_S before it.

    A failure of the run (or of the load) is returned as ``{'error': why}``.
    """
    try:
        if load == 'quiet':
            return run()
        with StandardLoad(folder / 'load') as standard:
            time.sleep(LOAD_SETTLE_S)
            out = run()
            standard.check()
            return out
    except Exception as err:  # a failed run is a result, not the end
        return {'error': str(err) if isinstance(err, RunFailedError)
                else f'{type(err).__name__}: {err}'}


# -- printing ---------------------------------------------------------------------------------

def _ms(v: float) -> str:
    return f'{v:.3f}' if v == v else 'nan'


def figures_text(r: dict[str, Any]) -> str:
    """The figures of a run (or of a median) in one line."""
    g0, g1 = GAP_COUNTS
    text = (f'applied {100 * r["applied"]:.2f} %, latency median {_ms(r["median_ms"])} p99 '
            f'{_ms(r["p99_ms"])} max {_ms(r["max_ms"])} ms, gaps >= {g0}: {r[f"gaps{g0}"]:g}, '
            f'>= {g1}: {r[f"gaps{g1}"]:g} (longest {r["longest_gap"]:g}), '
            f'timeouts {r["timeouts"]:g}, trips {r["trips"]:g}, {r["cores"]:.2f} cores')
    if 'device_cores' in r:
        text += (f' (virtual_rig {r["device_cores"]:.2f}), device ARMED '
                 f'{100 * r["armed_share"]:.1f} % of the window, left ARMED '
                 f'{r["disarms"]:g}x, late ticks {100 * r["late_ticks"]:.2f} %')
    return text


def run_text(r: dict[str, Any]) -> str:
    """One run's line."""
    if 'error' in r:
        return f'FAILED: {r["error"]}'
    text = f'{figures_text(r)}, balanced {"yes" if r["balanced"] else "NO"}'
    if r.get('killed'):
        text += f'; killed after {STOP_LIMIT_S:g} s of SIGINT: {", ".join(r["killed"])}'
    if r.get('nonzero_exits'):
        text += f'; exited non-zero: {", ".join(r["nonzero_exits"])}'
    return text


def median_of(runs: list[dict[str, Any]]) -> dict[str, float]:
    """The median of each figure over the runs that did not fail."""
    ok = [r for r in runs if 'error' not in r]
    keys = [k for k, v in ok[0].items() if isinstance(v, (int, float))] if ok else []
    return {k: statistics.median(float(r[k]) for r in ok) for k in keys}


def targets_text(runs: list[dict[str, Any]], median: dict[str, float]) -> str:
    """The targets of a loaded / rt-on condition and whether they hold."""
    ok = [r for r in runs if 'error' not in r]
    checks = [
        (f'applied >= {100 * TARGETS["applied"]:g} %',
         bool(ok) and median['applied'] >= TARGETS['applied']),
        (f'p99 <= {TARGETS["p99_ms"]:g} ms', bool(ok) and median['p99_ms'] <= TARGETS['p99_ms']),
        ('0 timeouts', bool(ok) and len(ok) == len(runs)
         and sum(r['timeouts'] for r in ok) == 0),
        ('every run balanced', bool(ok) and len(ok) == len(runs)
         and all(r['balanced'] for r in ok))]
    return 'targets: ' + ', '.join(f'{name} {"ok" if good else "MISSED"}'
                                   for name, good in checks)


def floor_text(r: dict[str, Any]) -> str:
    """The floor's figures in one line."""
    if 'error' in r:
        return f'FAILED: {r["error"]}'
    return (f'applied {100 * r["applied"]:.2f} %, latency median {_ms(r["median_ms"])} p99 '
            f'{_ms(r["p99_ms"])} ms, {r["cores"]:.2f} cores')


def print_floors(floors: dict[str, list[dict[str, Any]]]) -> None:
    """The medians of the floor runs, one line per load."""
    for name, rows in floors.items():
        good = [f for f in rows if 'error' not in f]
        text = floor_text({k: statistics.median(f[k] for f in good)
                           for k in good[0]}) if good else 'every run failed'
        print(f'  floor of five (bench_ring_floor, do-nothing nodes) {name:6} '
              f'({len(good)} of {len(rows)} ran): {text}')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=5)
    parser.add_argument('--seconds', type=float, default=60.0,
                        help='length of each run (sim) or window (rig), s')
    parser.add_argument('--graphs', nargs='+', choices=('composed', 'five', 'rig'),
                        default=['composed', 'five', 'rig'])
    parser.add_argument('--loads', nargs='+', choices=('quiet', 'loaded'),
                        default=['quiet', 'loaded'])
    parser.add_argument('--rt', nargs='+', choices=('off', 'on'), default=['off', 'on'])
    parser.add_argument('--priority', type=int, default=50,
                        help=f'realtime.priority with rt on (1..{DEVICE_PRIORITY - 1}: below '
                        f'the device)')
    parser.add_argument('--floor', action='store_true',
                        help="also bench_ring_floor's five-process floor, quiet and loaded")
    parser.add_argument('--keep', type=Path, metavar='DIR',
                        help='keep the logs (and the rig traces) in DIR')
    args = parser.parse_args()
    if not 1 <= args.priority < DEVICE_PRIORITY:
        parser.error(f'--priority must be 1..{DEVICE_PRIORITY - 1} (virtual_rig runs at '
                     f'{DEVICE_PRIORITY})')
    load_names = [n for n in ('quiet', 'loaded') if n in args.loads]
    conditions = list(itertools.product(args.graphs, load_names,
                                        [rt for rt in ('off', 'on') if rt in args.rt]))
    print(f'load average before: {" ".join(f"{v:.2f}" for v in os.getloadavg())} '
          f'(1, 5, 15 min), {os.cpu_count()} cores; {args.runs} runs x {args.seconds:g} s; '
          f'rt on = realtime.priority {args.priority}; the device at chrt -f '
          f'{DEVICE_PRIORITY}', flush=True)
    results: dict[tuple[str, str, str], list[dict[str, Any]]] = {c: [] for c in conditions}
    floors: dict[str, list[dict[str, Any]]] = {n: [] for n in load_names} if args.floor \
        else {}
    with contextlib.ExitStack() as stack:
        if args.keep:
            top = args.keep
            top.mkdir(parents=True, exist_ok=True)
        else:
            top = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix='bench_load_')))
        start = os.getpid() % DOMAINS[1]
        for k in range(args.runs):
            for graph, load, rt in conditions:
                folder = top / f'run{k + 1}_{graph}_{load}_rt{rt}'
                folder.mkdir(parents=True, exist_ok=True)
                domain = reserve_domain(*DOMAINS, start)
                priority = args.priority if rt == 'on' else 0

                def one(graph: str = graph, folder: Path = folder, domain: int = domain,
                        priority: int = priority) -> dict[str, Any]:
                    if graph == 'rig':
                        return run_rig(args.seconds, domain, folder, priority,
                                       args.keep is not None)
                    return run_sim(graph, args.seconds, domain, folder, priority)
                r = loaded(load, folder, one)
                results[graph, load, rt].append(r)
                print(f'  run {k + 1}/{args.runs} {graph:8} {load:6} rt {rt:3} (domain '
                      f'{domain}, load {os.getloadavg()[0]:.2f}): {run_text(r)}', flush=True)
                setup = r.get('setup') or []
                if setup and (rt == 'on' or any('refused' in s for s in setup)):
                    print(f'      set-up: {"; ".join(setup)}', flush=True)
                elif rt == 'on' and 'error' not in r:
                    print('      set-up: NO real-time set-up line logged', flush=True)
            for load in floors:
                folder = top / f'run{k + 1}_floor_{load}'
                folder.mkdir(parents=True, exist_ok=True)
                domain = reserve_domain(*DOMAINS, start)
                f = loaded(load, folder, lambda domain=domain: run_floor(args.seconds, domain))
                floors[load].append(f)
                print(f'  run {k + 1}/{args.runs} floor    {load:6} (domain {domain}): '
                      f'{floor_text(f)}', flush=True)
    print(f'medians of {args.runs} runs x {args.seconds:g} s, over the runs that did not fail')
    last_five = next((c for c in reversed(conditions) if c[0] == 'five'), None)
    for graph, load, rt in conditions:
        runs = results[graph, load, rt]
        ok = [r for r in runs if 'error' not in r]
        head = (f'  {graph:8} {load:6} rt {rt:3} ({len(ok)} of {len(runs)} ran, '
                f'{sum(1 for r in ok if r["balanced"])} balanced): ')
        median = median_of(runs)
        print(head + (figures_text(median) if ok else 'every run failed'))
        if load == 'loaded' and rt == 'on':
            print(f'      {targets_text(runs, median)}')
        if (graph, load, rt) == last_five:
            print_floors(floors)
    if last_five is None:
        print_floors(floors)
    print(f'load average after: {" ".join(f"{v:.2f}" for v in os.getloadavg())} '
          f'(1, 5, 15 min)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
