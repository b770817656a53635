"""The recorder in the composed graph, and the experiment command end to end."""

from __future__ import annotations

import json
from pathlib import Path
import subprocess
import sys

from graph_tools import fresh_domain_id, ros_env
import numpy as np
import pytest
import reference_loop as ref

from cip_ros.analysis import load_run
from cip_ros.core.config import load_config
from cip_ros.core.scenarios import config_dir
from cip_ros.graph.description import GraphArguments
from cip_ros.graph.topics import LOOP_TOPICS
from cip_ros.nodes.sim_graph import compose, plant_finished
from cip_ros.ros.spin import spin_nodes
from cip_ros.studies.engine import build_config
from cip_ros.tools import experiment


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
        assert series.stamp_ns is not None
        # Every sample, in order; a sample the plant resent (a reply later than
        # sim.resend_timeout_s on a loaded machine) is recorded as often as it was sent.
        assert list(np.unique(series.stamp_ns)) == [k * 1_000_000 for k in range(2001)], \
            topic.name
        assert series.count - 2001 == np.count_nonzero(np.diff(series.stamp_ns) == 0)


def _experiment(out: Path, jobs: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(Path(sys.executable).parent / 'experiment'), 'table2', '--duration', '2',
         '--out', str(out), '--progress', '1', '--workers', str(jobs), '--rig-like'],
        env=ros_env(fresh_domain_id()), capture_output=True, text=True, timeout=300)


@pytest.fixture(scope='module')
def parallel_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """Table II over 2 s with its rig-like runs, two at once: the report folder and output."""
    out = tmp_path_factory.mktemp('parallel') / 'report'
    result = _experiment(out, jobs=2)
    assert result.returncode == 0, result.stdout + result.stderr
    return out, result.stdout


def _results_without_paths(out: Path) -> str:
    results = json.loads((out / 'results.json').read_text())
    for run in results.values():
        run['graph'].pop('path')
        # What the run read, with the paths of its files: not a result.
        run['graph'].get('metadata', {}).pop('parameter_files', None)
    return json.dumps(results, sort_keys=True)


def test_experiment_command_writes_the_report(parallel_report: tuple[Path, str]) -> None:
    out, stdout = parallel_report
    assert '4 runs, 2 at a time' in stdout
    # Every line of a run says which run it is, however the runs interleave.
    for tag in ('[1/4] ilqr', '[2/4] ilqr_rig_like', '[3/4] smc_alpha0.7',
                '[4/4] smc_alpha0.7_rig_like'):
        assert f'{tag}: ilqr' in stdout or f'{tag}: smc' in stdout
        assert f'{tag}: done in' in stdout
        assert f'  {tag}:' in stdout and 's simulated' in stdout  # progress lines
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
    # The rig-like column: its own runs, with the effects on, measured from the encoder
    # reading; IAE_x and IAE_theta against a trapezoid over joint_states computed here.
    assert '| IAE_x (m s) graph | rig-like | ideal | paper |' in report
    for label in ('ilqr_rig_like', 'smc_alpha0.7_rig_like'):
        graph = results[label]['graph']
        assert graph['state_source'] == '/cip/joint_states'
        assert graph['metadata']['plant'] == 'rig_like'
        run = load_run(out / 'bags' / label)
        series = run.series('joint_states')
        t = run.time_s('joint_states')
        for name, joint in (('iae_x', 'cart'), ('iae_theta', 'pendulum')):
            want = ref.trapezoid(np.abs(series.column('position', joint)), t)
            assert graph['metrics'][name] == pytest.approx(want, rel=1e-9), (label, name)
        assert graph['metrics']['iac'] != results[label.removesuffix('_rig_like')]['graph'][
            'metrics']['iac']


def test_runs_in_parallel_give_the_results_of_runs_one_after_the_other(
        parallel_report: tuple[Path, str], tmp_path: Path) -> None:
    out = tmp_path / 'report'
    result = _experiment(out, jobs=1)
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'at a time' not in result.stdout
    # Every index, count and statistic of both runs, to the last digit.
    assert _results_without_paths(out) == _results_without_paths(parallel_report[0])


def test_a_rig_like_run_is_its_model_run_with_the_rig_like_file_over_it() -> None:
    base = load_config(config_dir() / 'cip_ros.yaml')
    model = experiment.experiment_specs('table2', base, 2.0)[0]
    rig = experiment.rig_like(model, experiment.rig_like_overrides())
    assert experiment.run_label(rig) == 'ilqr_rig_like' and rig.get('plant') == 'rig_like'
    assert build_config(rig.base, rig.overrides) == build_config(
        load_config(experiment.RIG_LIKE_FILE, base), model.overrides)
    _, parameters = experiment.graph_parameters(rig)
    assert parameters['effects.tip_mass_kg'] == load_config(
        experiment.RIG_LIKE_FILE, base).effects.tip_mass_kg
    assert (parameters['controller_type'], parameters['alpha']) == ('ilqr', 0.7)


def test_parallel_runs_hold_domains_no_other_process_holds() -> None:
    first = fresh_domain_id()  # held by this process: not handed out
    with experiment.reserved_domains(3, first) as mine:
        assert len(set(mine)) == 3 and first not in mine
        assert all(0 <= d <= experiment.MAX_DOMAIN_ID for d in mine)
        with experiment.reserved_domains(2, first) as others:
            assert not set(others) & set(mine)
    with experiment.reserved_domains(3, first) as again:  # released after the block
        assert again == mine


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
        assert run.series(topic).count == 2001, (topic.name, graph.stderr[-2000:])
