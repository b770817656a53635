"""A bag says what ran, whoever started the recorder, and /diagnostics keeps one clock per run.

- The recorder in a process of its own (as the launch file starts it), with no run
  description given to it: the bag names the controller, alpha, the scenario and the mode
  the other process's nodes run with, the parameter file they read and the package
  version, and ``analyze`` reports them.
- Every /diagnostics report of a run is stamped with the run's clock: simulated time in
  lock-step (plant_sim and the recorder too, which run on no /clock subscription of their
  own), the wall clock in real time.
"""

from __future__ import annotations

import json
from pathlib import Path
import subprocess
import sys
import time

from graph_tools import private_domain_id, ros_env
import pytest
from rosbags.highlevel import AnyReader

from cip_ros.analysis import load_run

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / 'config' / 'cip_ros.yaml'


def _diagnostics(bag: Path) -> list[tuple[str, int, int]]:
    """(status name, header stamp ns, log time ns) of every /diagnostics report."""
    out = []
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == '/diagnostics']
        for conn, log_ns, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            out += [(status.name, stamp, log_ns) for status in msg.status]
    return out


@pytest.fixture(scope='module')
def separate_recorder_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3 s lock-step run of sim_graph, recorded by a recorder process of its own."""
    bag = tmp_path_factory.mktemp('described') / 'bag'
    domain = private_domain_id()
    recorder = subprocess.Popen(
        [str(BIN / 'recorder'), '--ros-args', '--params-file', str(PARAMS),
         '-p', f'recorder.bag_path:={bag}'], env=ros_env(domain),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        graph = subprocess.run(
            [str(BIN / 'sim_graph'), '--ros-args', '--params-file', str(PARAMS),
             '-p', 'controller_type:=ilqr', '-p', 'alpha:=0.3', '-p', 'sim.duration_s:=3.0',
             '-p', 'sim.wait_for_subscribers:=2'], env=ros_env(domain),
            capture_output=True, text=True, timeout=180)
        assert graph.returncode == 0, graph.stderr[-3000:]
        time.sleep(0.5)
    finally:
        recorder.send_signal(2)
        out, _ = recorder.communicate(timeout=30)
    assert recorder.returncode == 0, out[-3000:]
    return bag


def test_a_recorder_of_its_own_writes_what_the_other_nodes_run(
        separate_recorder_bag: Path) -> None:
    metadata = load_run(separate_recorder_bag).metadata
    assert metadata['controller_type'] == 'ilqr'  # the graph's -p, not the recorder's file
    assert metadata['alpha'] == 0.3
    assert metadata['scenario'] == 'stabilization' and metadata['mode'] == 'lockstep'
    assert metadata['estimator.estimator_type'] == 'kalman'
    assert json.loads(str(metadata['q_diag'])) == [0.01, 0.001, 0.05, 0.002, 0.1]
    assert metadata['described_missing'] is None
    assert metadata['package_version'] not in (None, '', 'unknown')
    files = json.loads(str(metadata['parameter_files']))
    assert [name for name, _ in files] == [str(PARAMS)]
    assert 'controller_type: smc' in files[0][1]  # the recorder's own file, as it read it
    report = subprocess.run([str(BIN / 'analyze'), str(separate_recorder_bag)],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    for name, value in (('controller', 'ilqr'), ('alpha', '0.300'),
                        ('scenario', 'stabilization'), ('mode', 'lockstep')):
        assert f'| {name} | {value} |' in report.stdout, report.stdout


def test_lockstep_diagnostics_are_stamped_in_simulated_time(
        separate_recorder_bag: Path) -> None:
    reports = _diagnostics(separate_recorder_bag)
    names = {name.split(':')[0] for name, _, _ in reports}
    assert {'plant_sim', 'recorder', 'controller', 'stepper_driver'} <= names, names
    for name, stamp, _ in reports:
        assert 0 <= stamp <= 3.5e9, (name, stamp)  # the run's 3 s of simulated time


def test_realtime_diagnostics_are_stamped_in_wall_time(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    done = subprocess.run(
        [str(BIN / 'sim_graph'), '--record', '--ros-args', '-p', 'mode:=realtime',
         '-p', 'sim.duration_s:=2.0', '-p', f'recorder.bag_path:={bag}',
         '-p', 'diagnostics_period_s:=0.5'], env=ros_env(private_domain_id()),
        capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    reports = _diagnostics(bag)
    assert {name.split(':')[0] for name, _, _ in reports} >= {'plant_sim', 'recorder'}
    for name, stamp, log_ns in reports:
        assert abs(stamp - log_ns) < 1e9, (name, stamp, log_ns)
