"""Stopping an executable, and a recorder that cannot keep up: the loop never waits for ever.

- SIGINT or SIGTERM ends every executable within ``spin.STOP_LIMIT_S`` in each phase:
  while it reads a large parameters file, while it starts, while a lock-step loop runs
  (whose executor queue never empties), in real time, and while a lock-step plant waits
  for a recorder that is stopped; a recording comes out complete.
- A second signal ends the process at once, and ``repair`` completes its bag.
- Each node executable alone (as ``ros2 run`` starts it; plant_sim in both modes,
  rig_bridge configured on a virtual device) ends within the limit with exit code 0, and
  rig_graph, balancing on a virtual device, DISARMs it before it ends.
- Each command-line tool, stopped at work, ends within ``stopping.STOP_LIMIT_S`` in one
  line, with exit code 128 + the signal (virtual_rig: 0), its pool's processes gone, and
  its outputs complete or as they were (cip_ros.tools.stopping).
- A recorder that cannot write (a full disk, its bag folder removed, for both storages)
  or that stops answering never holds up a lock-step loop: the run ends normally, the bag
  says where and why it ends, and the failure is logged under the recorder, in one line.
- A real-time recorder on sqlite3 recommends mcap at start.

The processes are real executables; each run has its own ROS_DOMAIN_ID.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
import contextlib
from dataclasses import dataclass
import os
from pathlib import Path
import resource
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Any

from graph_tools import (
    call,
    fresh_domain_id,
    private_domain_id,
    ros_context,
    ros_env,
    spin_until,
)
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
import numpy as np
import pytest
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.impl.rcutils_logger import RcutilsLogger
from rclpy.node import Node
from rig_tools import ProcessRig, realtime_args, start_rigs
import serial
import yaml

from cip_ros.analysis import load_run
from cip_ros.bags.repair import repair_bag
from cip_ros.core.scenarios import config_dir
from cip_ros.device.protocol import DeviceMode, Fault, Status
from cip_ros.ros.spin import EXIT_OK, STOP_LIMIT_S
from cip_ros.testing.synthetic import LoopSignals, write_loop_bag
from cip_ros.tools import stopping

BIN = Path(sys.executable).parent
START_S = 90.0
"""How long an executable may take to come up on a loaded machine (imports, discovery)."""
STOP_MARGIN_S = 0.3
"""Allowance for this test's own polling of the process (it checks every 10 ms)."""


class Running:
    """An executable started with its output collected by a thread, line by line."""

    def __init__(self, args: Sequence[str], domain: int, *,
                 limits: dict[int, int] | None = None, session: bool = False) -> None:
        def preexec() -> None:
            for which, value in (limits or {}).items():
                resource.setrlimit(which, (value, value))
        self.proc = subprocess.Popen([str(BIN / args[0]), *args[1:]], env=ros_env(domain),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, preexec_fn=preexec if limits else None,
                                     start_new_session=session)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return ''.join(self.lines)

    def wait_for(self, text: str, timeout: float = START_S) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(text in line for line in self.lines):
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.01)
        raise AssertionError(f'no {text!r} in time:\n{self.output[-3000:]}')

    def stop_time(self, signum: int, timeout: float = 30.0, group: bool = False) -> float:
        """Send ``signum`` (``group``: to its process group, as Ctrl-C); the time to end (s)."""
        start = time.monotonic()
        if group:
            os.killpg(self.proc.pid, signum)
        else:
            self.proc.send_signal(signum)
        return self.ended_within(start, timeout)

    def ended_within(self, start: float, timeout: float = 30.0) -> float:
        while self.proc.poll() is None and time.monotonic() - start < timeout:
            time.sleep(0.01)
        elapsed = time.monotonic() - start
        self.finish()
        return elapsed

    def finish(self, timeout: float = 60.0) -> int:
        try:
            code = self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5.0)
        return code


def _no_traceback(run: Running) -> None:
    assert 'Traceback' not in run.output, run.output[-3000:]


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['INT', 'TERM'])
def test_a_signal_ends_a_running_graph_in_time_with_a_complete_bag(
        tmp_path: Path, mode: str, signum: int) -> None:
    bag = tmp_path / 'bag'
    run = Running(['sim_graph', '--record', '--ros-args', '-p', f'mode:={mode}',
                   '-p', 'sim.duration_s:=-1.0', '-p', f'recorder.bag_path:={bag}'],
                  private_domain_id())
    run.wait_for('armed on the first state estimate')
    time.sleep(1.0)
    elapsed = run.stop_time(signum)
    assert run.proc.returncode == 0, run.output[-3000:]
    assert elapsed < STOP_LIMIT_S + STOP_MARGIN_S, elapsed
    _no_traceback(run)
    assert (bag / 'metadata.yaml').is_file()
    assert load_run(bag).series('ground_truth/state').count > 500


def test_a_second_signal_ends_the_process_at_once_and_repair_completes_the_bag(
        tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    run = Running(['sim_graph', '--record', '--ros-args', '-p', 'mode:=realtime',
                   '-p', 'sim.duration_s:=-1.0', '-p', f'recorder.bag_path:={bag}',
                   '-p', 'recorder.flush_period_s:=0.1'], private_domain_id())
    run.wait_for('armed on the first state estimate')
    time.sleep(1.5)
    run.proc.send_signal(signal.SIGINT)
    time.sleep(0.002)
    start = time.monotonic()
    run.proc.send_signal(signal.SIGINT)
    elapsed = run.ended_within(start)
    # Ended by the second signal, or by the first if the stop was faster than 2 ms.
    assert run.proc.returncode in (-signal.SIGINT, 0), run.output[-3000:]
    assert elapsed < 0.2, elapsed
    if run.proc.returncode == 0:
        assert (bag / 'metadata.yaml').is_file()
        return
    repaired = tmp_path / 'repaired'
    repair_bag(bag, repaired)
    assert load_run(repaired).series('ground_truth/state').count > 500


def _big_parameters_file(path: Path, keys: int) -> None:
    body = {f'unknown_{i}': i for i in range(keys)}
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'alpha': 0.5, **body}}}))


@pytest.fixture(scope='module')
def big_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp('params') / 'big.yaml'
    _big_parameters_file(path, 200_000)
    return path


@pytest.mark.parametrize('delay_s', [0.3, 1.2, 2.5])
def test_a_signal_ends_the_start_up_of_a_large_parameters_file(
        big_file: Path, delay_s: float) -> None:
    """During imports, while the file is read, while the nodes are made."""
    run = Running(['sim_graph', '--ros-args', '--params-file', str(big_file)],
                  private_domain_id())
    time.sleep(delay_s)
    if run.proc.poll() is not None:
        pytest.fail(f'ended before the signal:\n{run.output[-2000:]}')
    elapsed = run.stop_time(signal.SIGINT)
    # While its modules load, Ctrl-C ends the process by the signal (cip_ros.tools.programs).
    assert run.proc.returncode in (0, -signal.SIGINT), run.output[-3000:]
    assert elapsed < STOP_LIMIT_S + STOP_MARGIN_S, elapsed
    _no_traceback(run)


def test_a_large_parameters_file_starts_in_bounded_time_with_a_bounded_report(
        big_file: Path) -> None:
    """200,000 unknown keys: named 20 times, counted once, the known one taken."""
    start = time.monotonic()
    run = Running(['sim_graph', '--ros-args', '--params-file', str(big_file),
                   '-p', 'sim.duration_s:=0.5', '-p', 'alhpa:=1'], private_domain_id())
    code = run.finish(timeout=120.0)
    elapsed = time.monotonic() - start
    assert code == 0, run.output[-3000:]
    warnings = [line for line in run.lines if 'WARN' in line]
    named = [line for line in warnings if 'is not a cip_ros parameter' in line]
    assert len(named) == 20, warnings[:25]
    assert sum('199980 more parameters' in line for line in warnings) == 1, warnings[-3:]
    # One more (-p, given to each of five nodes): counted once, by the first node.
    assert sum('1 more parameter given to /cip/' in line for line in warnings) == 1, warnings
    assert 'alpha = 0.5' in run.output
    assert len(run.lines) < 60, len(run.lines)
    assert elapsed < 60.0, elapsed  # rcl alone took 43 s to parse such a file


def test_a_recorder_that_stops_answering_does_not_hold_up_the_loop(tmp_path: Path) -> None:
    """Lock-step with a recorder of its own: stopped (SIGSTOP), the plant goes on.

    Then a signal ends the graph in time even while it waits, and the recorder, let go on
    and stopped, leaves a complete bag.
    """
    domain = private_domain_id()
    bag = tmp_path / 'bag'
    recorder = Running(['recorder', '--ros-args', '-p', f'recorder.bag_path:={bag}'], domain)
    graph = Running(['sim_graph', '--ros-args', '-p', 'sim.duration_s:=-1.0',
                     '-p', 'sim.wait_for_subscribers:=2'], domain)
    try:
        graph.wait_for('armed on the first state estimate')
        time.sleep(2.0)
        recorder.proc.send_signal(signal.SIGSTOP)
        graph.wait_for('the recorder has reported no progress', timeout=30.0)
        before = graph.output.count('\n')
        time.sleep(1.0)
        assert graph.proc.poll() is None, graph.output[-3000:]
        assert 'stalled' not in graph.output and graph.output.count('\n') >= before
        elapsed = graph.stop_time(signal.SIGTERM)
        assert graph.proc.returncode == 0, graph.output[-3000:]
        assert elapsed < STOP_LIMIT_S + STOP_MARGIN_S, elapsed
        _no_traceback(graph)
    finally:
        recorder.proc.send_signal(signal.SIGCONT)
        if graph.proc.poll() is None:
            graph.proc.kill()
    assert recorder.stop_time(signal.SIGINT) < STOP_LIMIT_S + STOP_MARGIN_S
    assert recorder.proc.returncode == 0, recorder.output[-3000:]
    assert (bag / 'metadata.yaml').is_file()
    assert load_run(bag).series('encoder/counts').count > 10


def test_a_signal_ends_a_plant_held_by_a_stopped_recorder(tmp_path: Path) -> None:
    """The plant holds its sample for the recorder (within the stall time): SIGINT ends it."""
    domain = private_domain_id()
    recorder = Running(['recorder', '--ros-args', '-p',
                        f'recorder.bag_path:={tmp_path / "bag"}'], domain)
    graph = Running(['sim_graph', '--ros-args', '-p', 'sim.duration_s:=-1.0',
                     '-p', 'sim.wait_for_subscribers:=2'], domain)
    try:
        graph.wait_for('armed on the first state estimate')
        time.sleep(0.5)
        recorder.proc.send_signal(signal.SIGSTOP)
        time.sleep(1.0)  # the plant is 0.5 s of samples ahead, then holds
        elapsed = graph.stop_time(signal.SIGINT)
        assert graph.proc.returncode == 0, graph.output[-3000:]
        assert elapsed < STOP_LIMIT_S + STOP_MARGIN_S, elapsed
    finally:
        recorder.proc.send_signal(signal.SIGCONT)
        recorder.proc.send_signal(signal.SIGINT)
        recorder.finish()
        if graph.proc.poll() is None:
            graph.proc.kill()


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_full_disk_in_lockstep_ends_the_recording_not_the_run(
        tmp_path: Path, storage: str) -> None:
    """A 2 MB file-size limit: the bag stops, the 6 s run ends normally, the bag says why."""
    bag = tmp_path / 'bag'
    run = Running(['sim_graph', '--record', '--ros-args', '-p', 'sim.duration_s:=6.0',
                   '-p', f'recorder.bag_path:={bag}', '-p', f'recorder.storage:={storage}'],
                  private_domain_id(), limits={resource.RLIMIT_FSIZE: 2_000_000})
    code = run.finish(timeout=120.0)
    assert code == 0, run.output[-3000:]
    _no_traceback(run)
    assert 'finished 6001 samples' in run.output
    errors = [line for line in run.lines if '[ERROR]' in line]
    assert errors and all('[cip.recorder]' in line for line in errors), errors
    assert sum('recording stopped:' in line for line in errors) == 1, errors
    metadata = yaml.safe_load((bag / 'metadata.yaml').read_text())
    stopped = metadata['rosbag2_bagfile_information']['custom_data']['recording_stopped']
    assert 'File too large' in stopped or 'disk I/O error' in stopped or 'full' in stopped
    kept = load_run(bag).series('encoder/counts').count
    assert 100 < kept < 6001, kept
    assert os.path.getsize(next(bag.glob('bag_0.*'))) <= 2_000_000


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_bag_folder_removed_mid_run_ends_in_one_line_not_a_hang(
        tmp_path: Path, storage: str) -> None:
    """Lock-step, 3 s: the folder goes once the file holds some samples; the run ends."""
    bag = tmp_path / 'bag'
    run = Running(['sim_graph', '--record', '--ros-args', '-p', 'sim.duration_s:=3.0',
                   '-p', f'recorder.bag_path:={bag}', '-p', f'recorder.storage:={storage}'],
                  private_domain_id())
    storage_file = bag / f'bag_0.{"mcap" if storage == "mcap" else "db3"}'
    deadline = time.monotonic() + START_S
    while not (storage_file.exists() and storage_file.stat().st_size > 100_000):
        assert run.proc.poll() is None and time.monotonic() < deadline, run.output[-3000:]
        time.sleep(0.005)
    shutil.rmtree(bag)
    code = run.finish(timeout=60.0)
    assert code == EXIT_OK, run.output[-3000:]
    _no_traceback(run)
    assert 'finished 3001 samples' in run.output, run.output[-3000:]
    errors = [line for line in run.lines if '[ERROR]' in line]
    assert len(errors) == 1 and '[cip.recorder]: recording stopped: ' in errors[0], errors
    assert f'{bag}/bag_0.' in errors[0] and 'was removed while recording' in errors[0]
    assert not bag.exists()


# The command-line tools (cip_ros.tools.stopping), each stopped while at work.

TOOL_STOP_S = stopping.STOP_LIMIT_S + STOP_MARGIN_S


@dataclass
class ToolRun:
    """A tool at work: its command line, how to know it works, what it must leave."""

    args: list[str]
    started: Callable[[Running], None]
    """Returns once the tool is at work (a line, an input taken, a file open)."""
    leaves: Callable[[], None]
    """Asserts the state of its outputs once it is stopped."""
    group: bool = False
    """The signal goes to its process group (its pool's processes too), as Ctrl-C's."""


def _descendants(pid: int) -> set[int]:
    """The processes below ``pid`` (read from /proc)."""
    parents: dict[int, int] = {}
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            parents[int(stat.parent.name)] = int(stat.read_text().rsplit(')', 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
    found, todo = set(), [pid]
    while todo:
        above = todo.pop()
        below = [child for child, parent in parents.items() if parent == above]
        found.update(below)
        todo += below
    return found


def _gone(pids: set[int], within_s: float = 2.0) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        if not any(Path(f'/proc/{pid}').exists() and 'Z' not in _state(pid) for pid in pids):
            return True
        time.sleep(0.05)
    return False


def _state(pid: int) -> str:
    try:
        return Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except OSError:
        return 'Z'


def _line(text: str, then_s: float = 0.0) -> Callable[[Running], None]:
    def started(run: Running) -> None:
        run.wait_for(text)
        time.sleep(then_s)
    return started


def _feed(fifo: Path, text: str, then_s: float) -> Callable[[Running], None]:
    """The tool reads its input from ``fifo``: it is past its imports once it opens it."""
    os.mkfifo(fifo)

    def started(run: Running) -> None:
        fifo.write_text(text)  # blocks until the tool opens the FIFO
        time.sleep(then_s)
    return started


def _until(condition: Callable[[int], bool]) -> Callable[[Running], None]:
    def started(run: Running) -> None:
        deadline = time.monotonic() + START_S
        while not condition(run.proc.pid):
            assert run.proc.poll() is None and time.monotonic() < deadline, run.output[-3000:]
            time.sleep(0.005)
    return started


def _reading(path: Path) -> Callable[[int], bool]:
    """The process has ``path`` open."""
    def condition(pid: int) -> bool:
        with contextlib.suppress(OSError):
            return any(os.readlink(fd) == str(path) for fd in Path(f'/proc/{pid}/fd').iterdir())
        return False
    return condition


def _nothing_in(folder: Path, *names: str) -> Callable[[], None]:
    def leaves() -> None:
        assert not [n for n in names if (folder / n).exists()], list(folder.iterdir())
        assert not list(folder.rglob('.*partial*')), list(folder.rglob('*'))
    return leaves


def _sweep(tmp: Path, bag: Path) -> ToolRun:
    return ToolRun(['sweep', '--grid', 'alpha=0.3:0.9:8', '--duration', '200', '--workers', '2',
                    '--progress', '0.2', '--out', str(tmp / 'new' / 'sweep')],
                   _line(' runs, '), _nothing_in(tmp, 'new'))


def _bags_complete(out: Path) -> Callable[[], None]:
    def leaves() -> None:
        assert not (out / 'report.md').exists() and not list(out.rglob('.*partial*'))
        bags = list((out / 'bags').iterdir())
        assert bags and all((b / 'metadata.yaml').is_file() for b in bags), bags
        # Each reads as a bag; the one whose progress was seen has the samples so far.
        assert max(load_run(b).series('ground_truth/state').count for b in bags) > 10
    return leaves


ARMED = 'armed on the first state estimate'


def _experiment_pool(tmp: Path, bag: Path) -> ToolRun:
    return ToolRun(['experiment', 'table2', '--duration', '20', '--workers', '2',
                    '--out', str(tmp / 'report')],
                   _line(ARMED, 0.3), _bags_complete(tmp / 'report'), group=True)


def _experiment(tmp: Path, bag: Path) -> ToolRun:
    return ToolRun(['experiment', 'table2', '--duration', '20', '--workers', '1',
                    '--out', str(tmp / 'report')],
                   _line(ARMED, 0.3), _bags_complete(tmp / 'report'))


def _calibrate(tmp: Path, bag: Path) -> ToolRun:
    return ToolRun(['calibrate', '--samples', '8', '--iterations', '2', '--duration', '20',
                    '--no-held-out', '--workers', '1', '--progress', '0.2',
                    '--out', str(tmp / 'out'), '--config-dir', str(tmp / 'cfg')],
                   _line(' runs, '), _nothing_in(tmp, 'out', 'cfg'))


def _simulate(tmp: Path, bag: Path) -> ToolRun:
    scenarios = (config_dir() / 'scenarios.yaml').read_text()
    return ToolRun(['simulate', '--duration', '600', '--scenarios', str(tmp / 'fifo')],
                   _feed(tmp / 'fifo', scenarios, 0.3), lambda: None)


def _analyze(tmp: Path, bag: Path) -> ToolRun:
    return ToolRun(['analyze', *[str(bag)] * 4, '--csv', str(tmp / 'runs.csv'), '--markdown',
                    str(tmp / 'runs.md'), '--figures', str(tmp / 'figures')],
                   _until(_reading(next(bag.glob('*.mcap')))),
                   _nothing_in(tmp, 'runs.csv', 'runs.md', 'figures'))


def _repair(tmp: Path, bag: Path) -> ToolRun:
    return ToolRun(['repair', str(bag), str(tmp / 'repaired')],
                   _until(lambda pid: (tmp / 'repaired').exists()), _nothing_in(tmp, 'repaired'))


def _reference(tmp: Path, bag: Path) -> ToolRun:
    """The second page's temporary file is a FIFO nobody reads: stopped while it writes."""
    (tmp / 'docs').mkdir()

    def started(run: Running) -> None:
        os.mkfifo(tmp / 'docs' / f'.topics.md.partial-{run.proc.pid}')
        _until(lambda pid: any((tmp / 'docs').glob('.parameters.md.partial-*')))(run)
        time.sleep(0.05)
    return ToolRun(['reference', '--root', str(tmp)], started,
                   _nothing_in(tmp / 'docs', 'parameters.md', 'topics.md'))


TOOL_RUNS: dict[str, tuple[Callable[[Path, Path], ToolRun], int]] = {
    'sweep': (_sweep, signal.SIGINT), 'experiment_pool': (_experiment_pool, signal.SIGINT),
    'experiment': (_experiment, signal.SIGTERM), 'calibrate': (_calibrate, signal.SIGINT),
    'simulate': (_simulate, signal.SIGTERM), 'analyze': (_analyze, signal.SIGINT),
    'repair': (_repair, signal.SIGINT), 'reference': (_reference, signal.SIGINT),
}
"""Each tool at work, and the signal it gets; rig_check and virtual_rig: below."""


@pytest.fixture(scope='module')
def synthetic_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete 40 s loop bag (about 40 MB): analyze and repair take seconds over it."""
    bag = tmp_path_factory.mktemp('bags') / 'run'
    t = np.arange(40_000) / 1000.0
    write_loop_bag(bag, LoopSignals.make(t, 0.05 * np.sin(t), 0.01 * np.cos(t), np.sin(2 * t)),
                   fast=True)
    return bag


def _stopped_in_one_line(run: Running, tool: str, signum: int) -> None:
    _no_traceback(run)
    lines = [line for line in run.lines if 'stopped by' in line]
    assert len(lines) == 1, run.output[-3000:]
    assert lines[0].startswith(f'{tool}: stopped by {signal.Signals(signum).name}; '), lines


@pytest.mark.parametrize('name', list(TOOL_RUNS))
def test_a_signal_ends_a_tool_at_work_in_time_in_one_line(
        tmp_path: Path, synthetic_bag: Path, name: str) -> None:
    """Ended within the limit, 128 + the signal, its processes gone, its outputs whole."""
    make, signum = TOOL_RUNS[name]
    tool = make(tmp_path, synthetic_bag)
    run = Running(tool.args, private_domain_id(), session=tool.group)
    try:
        tool.started(run)
        started = _descendants(run.proc.pid)
        elapsed = run.stop_time(signum, group=tool.group)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    print(f'{name}: ended {elapsed:.3f} s after {signal.Signals(signum).name}')
    assert elapsed < TOOL_STOP_S, (elapsed, run.output[-3000:])
    assert run.proc.returncode == 128 + signum, run.output[-3000:]
    _stopped_in_one_line(run, tool.args[0], signum)
    assert _gone(started), started
    tool.leaves()


def test_a_second_signal_ends_a_tool_and_its_pool_at_once(tmp_path: Path) -> None:
    tool = _sweep(tmp_path, tmp_path)
    run = Running(tool.args, private_domain_id())
    try:
        tool.started(run)
        started = _descendants(run.proc.pid)
        run.proc.send_signal(signal.SIGINT)
        time.sleep(0.002)
        start = time.monotonic()
        run.proc.send_signal(signal.SIGINT)
        elapsed = run.ended_within(start)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    # Ended by the second signal, or by the first if its stop took less than 2 ms.
    assert run.proc.returncode in (-signal.SIGINT, 130), run.output[-3000:]
    assert elapsed < 0.2, elapsed
    _no_traceback(run)
    assert _gone(started), started
    assert not list(tmp_path.rglob('sweep.csv'))


def test_a_signal_ends_rig_check_mid_check_and_virtual_rig_cleanly(tmp_path: Path) -> None:
    """rig_check waiting for the operator: 130, the port let go; virtual_rig: 0, its trace whole.

    virtual_rig is a device that runs until it is stopped: its stop is its normal end, as a
    node's is.
    """
    link, trace = tmp_path / 'rig', tmp_path / 'trace.csv'
    domain = private_domain_id()
    rig = Running(['virtual_rig', '--link', str(link), '--trace', str(trace)], domain)
    try:
        rig.wait_for(str(link))
        check = Running(['rig_check', str(link), '--no-motion', '--interactive',
                         '--wait-s', '30'], domain)
        check.wait_for('rig_check: now')
        elapsed = check.stop_time(signal.SIGINT)
        print(f'rig_check: ended {elapsed:.3f} s after SIGINT')
        assert elapsed < TOOL_STOP_S, elapsed
        assert check.proc.returncode == 130, check.output
        _stopped_in_one_line(check, 'rig_check', signal.SIGINT)
        serial.Serial(str(link), exclusive=True).close()  # rig_check let the port go
        elapsed = rig.stop_time(signal.SIGTERM)
    finally:
        if rig.proc.poll() is None:
            rig.proc.kill()
    print(f'virtual_rig: ended {elapsed:.3f} s after SIGTERM')
    assert elapsed < TOOL_STOP_S, elapsed
    assert rig.proc.returncode == 0, rig.output
    _no_traceback(rig)
    lines = trace.read_text().splitlines()
    assert len(lines) > 100 and len({line.count(',') for line in lines}) == 1
    assert not link.exists()


# Each node executable on its own, as `ros2 run cip_ros NAME` starts it, and the rig's.

ROOT = Path(__file__).resolve().parents[2]
NODE_READY = 'cip_stop_probe'
"""An unknown parameter: the node names it in a WARN line as it declares its parameters,
the last step before it spins."""
ALONE: dict[str, tuple[str, list[str], int]] = {
    'plant_sim': ('plant_sim', ['-p', 'mode:=realtime'], signal.SIGTERM),
    'plant_sim_lockstep': ('plant_sim', ['-p', 'mode:=lockstep'], signal.SIGINT),
    'encoder_driver': ('encoder_driver', ['-p', 'mode:=realtime'], signal.SIGINT),
    'state_estimator': ('state_estimator', ['-p', 'mode:=realtime'], signal.SIGINT),
    'controller': ('controller', ['-p', 'mode:=realtime'], signal.SIGTERM),
    'stepper_driver': ('stepper_driver', ['-p', 'mode:=realtime'], signal.SIGINT),
    'rig_bridge': ('rig_bridge', ['-p', 'mode:=realtime'], signal.SIGTERM),
}
"""Test id -> (executable, its parameters, the signal it gets). Alone, each waits for its
inputs (plant_sim in real time runs its 1 kHz loop; in lock-step it waits for its
subscribers); rig_bridge is configured first: the device's port open, the handshake done."""


@dataclass
class Alone:
    """The executables of :data:`ALONE`, started at once, each on a domain of its own."""

    runs: dict[str, Running]
    domains: dict[str, int]
    link: Path
    """rig_bridge's device (``virtual_rig --link``)."""


@pytest.fixture(scope='module')
def alone(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Alone]:
    """Start them concurrently: their imports overlap, so the whole costs one start-up."""
    folder = tmp_path_factory.mktemp('alone')
    link = folder / 'rig'
    rig = ProcessRig(folder, 'bridge_rig', ['--link', str(link)])
    domains = {name: private_domain_id() for name in ALONE}
    runs: dict[str, Running] = {}
    try:
        for name, (exe, args, _) in ALONE.items():
            if exe == 'rig_bridge':
                rig.wait_for_path()  # the link is there
                args = [*args, '-p', f'rig.port:={link}']
            runs[name] = Running([exe, '--ros-args', *args, '-p', f'{NODE_READY}:=1'],
                                 domains[name])
        yield Alone(runs, domains, link)
    finally:
        for run in runs.values():
            if run.proc.poll() is None:
                run.proc.kill()
            run.finish()
        rig.close()


def _configure(domain: int, node: str) -> bool:
    """The lifecycle transition configure of ``node``, from a context of the test's own."""
    with ros_context(domain) as context:
        probe = Node('stop_probe', context=context)
        executor = EventsExecutor(context=context)
        executor.add_node(probe)
        try:
            client: Any = probe.create_client(ChangeState, f'{node}/change_state')
            assert spin_until(executor, client.service_is_ready, START_S), node
            request = ChangeState.Request()
            request.transition = Transition(id=Transition.TRANSITION_CONFIGURE)
            return bool(call(executor, client.call_async(request), 30.0).success)
        finally:
            executor.shutdown()
            probe.destroy_node()


@pytest.mark.parametrize('name', list(ALONE))
def test_a_signal_ends_each_node_executable_alone_in_time(alone: Alone, name: str) -> None:
    """Spinning on its own: ended within the limit, exit code 0 (a stop is a node's end)."""
    run, (executable, _, signum) = alone.runs[name], ALONE[name]
    run.wait_for(f"parameter '{NODE_READY}' given to /cip/{executable}")
    if executable == 'rig_bridge':
        assert _configure(alone.domains[name], f'/cip/{executable}'), run.output[-3000:]
        run.wait_for('configured: cip-virtual-rig')
    time.sleep(0.3)  # spinning
    elapsed = run.stop_time(signum)
    print(f'{name}: ended {elapsed:.3f} s after {signal.Signals(signum).name}')
    assert run.proc.returncode == EXIT_OK, run.output[-3000:]
    assert elapsed < STOP_LIMIT_S + STOP_MARGIN_S, (elapsed, run.output[-3000:])
    _no_traceback(run)
    if executable == 'rig_bridge':  # it let the device's port go
        serial.Serial(str(alone.link), exclusive=True).close()


RIG_PARAMS = ['--params-file', str(ROOT / 'config' / 'cip_ros.yaml'),
              '-p', 'rig.command_timeout_s:=0.1', '-p', 'safety.command_timeout_s:=0.1']
"""As test/nodes/test_rig_graph.py runs rig_graph: a device timeout of 0.1 s."""


def test_a_signal_ends_rig_graph_with_the_cart_stopped_first(tmp_path: Path) -> None:
    """Balancing on a virtual device: SIGINT, the bridge DISARMs, then the process ends.

    The bridge logs the outputs off once the device's STATE says so, before the nodes are
    gone; the device's trace shows the stop as a DISARM (no command timeout of its own).
    """
    rig = start_rigs(tmp_path, {'rig': ['--hold']})['rig']
    run = Running(['rig_graph', '--ros-args', *RIG_PARAMS, '-p', f'rig.port:={rig.path}',
                   *realtime_args()], private_domain_id())
    try:
        run.wait_for('active: the device is armed')
        rig.wait(lambda r: bool(r.status & Status.COMMAND_APPLIED), START_S,
                 'the first applied COMMAND')
        time.sleep(0.5)
        armed = rig.last()
        elapsed = run.stop_time(signal.SIGINT)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
        rig.close()  # the device ticks on after the host's end: its trace holds the stop
    rig.read()
    print(f'rig_graph: ended {elapsed:.3f} s after SIGINT')
    assert run.proc.returncode == EXIT_OK, run.output[-3000:]
    assert elapsed < STOP_LIMIT_S + STOP_MARGIN_S, (elapsed, run.output[-3000:])
    _no_traceback(run)
    # Said by the bridge once the device's STATE showed the outputs off, so before the end.
    assert 'inactive: the device is disarmed, its outputs are off' in run.output, \
        run.output[-3000:]
    after = [r for r in rig.rows if r.t_us > armed.t_us]
    stop = next(r for r in after if r.mode == DeviceMode.DISARMED)
    assert stop.rate_millisteps_s == 0 and not stop.status & Status.OUTPUTS_ENABLED, stop
    assert all(r.mode == DeviceMode.DISARMED for r in after[after.index(stop):])
    assert not any(r.faults & Fault.COMMAND_TIMEOUT for r in rig.rows), 'a device timeout'


def test_a_real_time_recorder_on_sqlite3_recommends_mcap(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Item 9 of issue 22: sqlite3 in real time warns at start; mcap, or lock-step, does not."""
    import rclpy

    from cip_ros.nodes.recorder import Recorder
    warnings: list[str] = []
    real = RcutilsLogger.warning

    def warning(self: RcutilsLogger, message: str, **kwargs: Any) -> bool:
        warnings.append(message)
        return bool(real(self, message, **kwargs))
    monkeypatch.setattr(RcutilsLogger, 'warning', warning)
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    recommended = {}
    for mode, storage in (('realtime', 'sqlite3'), ('realtime', 'mcap'),
                          ('lockstep', 'sqlite3')):
        warnings.clear()
        rclpy.init(args=['--ros-args', '-p', f'mode:={mode}', '-p',
                         f'recorder.storage:={storage}', '-p',
                         f'recorder.bag_path:={tmp_path / f"{mode}_{storage}"}'])
        try:
            Recorder().destroy_node()
        finally:
            rclpy.try_shutdown()
        recommended[mode, storage] = [w for w in warnings if 'recorder.storage:=mcap' in w]
    line, = recommended['realtime', 'sqlite3']
    assert line.startswith('recorder.storage = sqlite3 in real time: ') and \
        'recorder.storage:=mcap is recommended' in line, line
    assert recommended['realtime', 'mcap'] == recommended['lockstep', 'sqlite3'] == []
    assert (tmp_path / 'realtime_sqlite3' / 'metadata.yaml').is_file()
