"""The recorder in the composed graph, and the experiment command end to end."""

from __future__ import annotations

import json
from pathlib import Path
import subprocess
import sys

from graph_tools import fresh_domain_id, ros_env
import pytest
import reference_loop as ref

from cip_ros.analysis.bagdata import load_run
from cip_ros.graph.description import GraphArguments
from cip_ros.nodes.sim_graph import compose, plant_finished
from cip_ros.nodes.spin import spin_nodes
from cip_ros.topics import LOOP_TOPICS


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_recorder_gets_every_sample_of_every_loop_topic(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, storage: str) -> None:
    monkeypatch.setenv('ROS_DOMAIN_ID', str(fresh_domain_id()))
    bag = tmp_path / 'bag'

    extra = {'recorder.storage': storage,
             'recorder.metadata_json': '{"controller_type": "smc", "alpha": 0.7}'}
    graph = GraphArguments(record=True, bag_path=str(bag), extra=extra)
    code = spin_nodes(compose(graph), ['--ros-args', '-p', 'sim.duration_s:=2.0'],
                      until=plant_finished)
    assert code == 0
    run = load_run(bag)
    assert (bag / 'metadata.yaml').is_file()
    assert run.metadata['controller_type'] == 'smc'
    for topic in LOOP_TOPICS:
        series = run.series(topic)
        assert series.count == 2001, topic.name
        assert series.stamp_ns is not None
        assert list(series.stamp_ns[:3]) == [0, 1_000_000, 2_000_000]


def test_experiment_command_writes_the_report(tmp_path: Path) -> None:
    out = tmp_path / 'report'
    result = subprocess.run(
        [str(Path(sys.executable).parent / 'experiment'), 'table2', '--duration', '2',
         '--out', str(out), '--progress', '1'], env=ros_env(fresh_domain_id()),
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert '[2/2] smc_alpha0.7' in result.stdout
    assert 'simulated' in result.stdout  # progress lines
    report = (out / 'report.md').read_text()
    assert 'Table II' in report and '| ilqr |' in report and '| smc_alpha0.7 |' in report
    assert '1.6714' in report and '0.6233' in report  # the paper's values beside
    # The computed indices against the independent implementation: the graph (encoders
    # and the Kalman filter) over 2 s, where quantisation has not yet made the runs
    # diverge, and the offline ideal-sensor column.
    results = json.loads((out / 'results.json').read_text())
    for label, controller in (('ilqr', 'ilqr'), ('smc_alpha0.7', 'smc')):
        graph = ref.run(controller, 2.0, sensors='encoders').indices()
        ideal = ref.run(controller, 2.0, sensors='ideal').indices()
        for name in ('iae_x', 'iae_theta', 'iac'):
            assert results[label]['graph']['metrics'][name] == pytest.approx(
                graph[name], rel=1e-6), (label, name)
            assert results[label]['ideal'][name] == pytest.approx(ideal[name], rel=1e-9)
    for name in ('cart_position', 'pendulum_angle', 'control_input'):
        assert (out / 'figures' / 'table2' / f'{name}.png').stat().st_size > 10_000
    for label in ('ilqr', 'smc_alpha0.7'):
        assert (out / 'bags' / label / 'metadata.yaml').is_file()


def test_experiment_rejects_a_bad_parameter_file(tmp_path: Path) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    k_sw: 0.0\n')
    result = subprocess.run(
        [str(Path(sys.executable).parent / 'experiment'), 'table2', '--params', str(bad),
         '--out', str(tmp_path / 'r')], env=ros_env(fresh_domain_id()),
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert 'k_sw = 0.0 must be >= 0.001' in result.stderr


def test_recorder_process_leaves_a_complete_bag_on_sigterm(tmp_path: Path) -> None:
    domain = fresh_domain_id()
    bag = tmp_path / 'bag'
    bindir = Path(sys.executable).parent
    recorder = subprocess.Popen([str(bindir / 'recorder'), '--ros-args', '-p',
                                 f'recorder.bag_path:={bag}'], env=ros_env(domain),
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    # The plant waits for both subscribers of its counts: the encoder driver and
    # the recorder, which subscribes to them only once every other topic is matched.
    graph = subprocess.run([str(bindir / 'sim_graph'), '--ros-args', '-p', 'sim.duration_s:=2.0',
                            '-p', 'sim.wait_for_subscribers:=2'], env=ros_env(domain),
                           capture_output=True, text=True, timeout=120)
    assert graph.returncode == 0, graph.stdout + graph.stderr
    recorder.terminate()  # SIGTERM
    out, _ = recorder.communicate(timeout=30)
    assert recorder.returncode == 0, out
    assert (bag / 'metadata.yaml').is_file()
    run = load_run(bag)
    for topic in LOOP_TOPICS:
        assert run.series(topic).count == 2001, topic.name
