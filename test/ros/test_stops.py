"""Stopping an executable, and a recorder that cannot keep up: the loop never waits for ever.

- SIGINT or SIGTERM ends every executable within ``spin.STOP_LIMIT_S`` in each phase:
  while it reads a large parameters file, while it starts, while a lock-step loop runs
  (whose executor queue never empties), in real time, and while a lock-step plant waits
  for a recorder that is stopped; a recording comes out complete.
- A second signal ends the process at once, and ``repair`` completes its bag.
- A recorder that cannot write (a full disk, for both storages) or that stops answering
  never holds up a lock-step loop: the run ends normally, the bag says where and why it
  ends, and the failure is logged under the recorder.

The processes are real executables; each run has its own ROS_DOMAIN_ID.
"""

from __future__ import annotations

from collections.abc import Sequence
import os
from pathlib import Path
import resource
import signal
import subprocess
import sys
import threading
import time

from graph_tools import private_domain_id, ros_env
import pytest
import yaml

from cip_ros.analysis import load_run
from cip_ros.bags.repair import repair_bag
from cip_ros.ros.spin import STOP_LIMIT_S

BIN = Path(sys.executable).parent
START_S = 90.0
"""How long an executable may take to come up on a loaded machine (imports, discovery)."""
STOP_MARGIN_S = 0.3
"""Allowance for this test's own polling of the process (it checks every 10 ms)."""


class Running:
    """An executable started with its output collected by a thread, line by line."""

    def __init__(self, args: Sequence[str], domain: int, *,
                 limits: dict[int, int] | None = None) -> None:
        def preexec() -> None:
            for which, value in (limits or {}).items():
                resource.setrlimit(which, (value, value))
        self.proc = subprocess.Popen([str(BIN / args[0]), *args[1:]], env=ros_env(domain),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, preexec_fn=preexec if limits else None)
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

    def stop_time(self, signum: int, timeout: float = 30.0) -> float:
        """Send ``signum``; how long the process took to end (s)."""
        start = time.monotonic()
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
