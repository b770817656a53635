"""The sweep engine and the ``sweep`` tool: grids, samples, local cores, a Dask cluster.

Rows are checked against runs made here with ``run_closed_loop``; the local pool and the
Dask cluster must give the in-process rows exactly.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
import os
from pathlib import Path
import sys

import numpy as np
import pytest
import reference_loop as ref

from cip_ros.core.config import Config, from_flat
from cip_ros.core.errors import ConfigError
from cip_ros.core.runner import run_closed_loop
from cip_ros.core.scenarios import Scenario
from cip_ros.studies import engine as engine_module
from cip_ros.studies.engine import Engine, run_one, RunSpec, WORKER_ENVIRON
from cip_ros.studies.grid import expand, parse_axis, parse_sampled
from cip_ros.tools import sweep

SHORT = 0.5
"""Run length of the tests' sweeps (s)."""


def _table(path: Path) -> list[dict[str, str]]:
    with path.open() as stream:
        return list(csv.DictReader(stream))


def test_grid_axes_and_samples_expand_to_the_product() -> None:
    assert parse_axis('alpha=0.3:0.9:4').values == pytest.approx((0.3, 0.5, 0.7, 0.9))
    assert parse_axis('controller_type=ilqr,smc').values == ('ilqr', 'smc')
    assert parse_axis('effects.actuation_delay_samples=0,2').values == (0, 2)
    assert parse_axis('q_diag[2]=0.05,0.1').name == 'q_diag[2]'
    axes = [parse_axis('alpha=0.3,0.7'), parse_axis('k_sw=0.5,1,2')]
    assert len(expand(axes, [], 0, 0)) == 6
    lag = parse_sampled('effects.drive_lag_s=uniform:0:0.02')
    points = expand(axes, [lag], 5, 3)
    assert len(points) == 30 and points == expand(axes, [lag], 5, 3)
    drawn = [dict(p)['effects.drive_lag_s'] for p in points]
    assert all(0.0 <= v <= 0.02 for v in drawn) and len(set(drawn)) == 30
    delays = expand([], [parse_sampled('effects.actuation_delay_samples=integers:0:2')], 200, 1)
    assert {dict(p)['effects.actuation_delay_samples'] for p in delays} == {0, 1, 2}


@pytest.mark.parametrize(('item', 'message'), [
    ('alpah=0.3', "unknown parameter 'alpah'"),
    ('q_diag[7]=1', 'q_diag has no entry 7'),
    ('alpha=0.3:0.9', 'start:stop:count'),
    ('alpha=0.3:0.9:2.5', 'whole number'),
    ('alpha', 'NAME=VALUES'),
])
def test_bad_grid_axes_are_refused_with_the_reason(item: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace('[', r'\[')):
        parse_axis(item)


@pytest.mark.parametrize(('item', 'message'), [
    ('effects.tip_mass_kg=gauss:0:1', 'must be one of uniform'),
    ('effects.tip_mass_kg=uniform:1:0', 'must not exceed'),
    ('effects.tip_mass_kg=loguniform:0:1', 'low > 0'),
])
def test_bad_distributions_are_refused_with_the_reason(item: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_sampled(item)


def test_a_row_holds_the_runs_indices_on_readings_and_truth(stabilization: Scenario) -> None:
    spec = RunSpec(Config(), stabilization, (('alpha', 0.5), ('q_diag[0]', 0.02),
                                             ('initial.theta_rad', 0.1)), duration_s=SHORT)
    row = run_one(spec)
    config = from_flat({'alpha': 0.5, 'q_diag': (0.02, 0.001, 0.05, 0.002, 0.1)}, Config())
    scenario = Scenario('s', '', 50.0, stabilization.initial_state._replace(
        pendulum_angle_rad=0.1), stabilization.disturbance)
    run = run_closed_loop(config, scenario, duration_s=SHORT)
    t = run.time_s
    assert row['iae_theta'] == pytest.approx(ref.trapezoid(np.abs(run.measured[:, 1]), t),
                                             rel=1e-12)
    assert row['iae_theta_true'] == pytest.approx(
        ref.trapezoid(np.abs(run.true_state[:, 2]), t), rel=1e-12)
    assert row['iac'] == pytest.approx(ref.trapezoid(np.abs(run.command_m_s2), t), rel=1e-12)
    assert row['balanced'] == 1.0 and row['error'] == ''
    assert math.isnan(row['window_peak_cart_m'])


def test_a_run_that_cannot_be_designed_is_a_row_with_its_error(stabilization: Scenario) -> None:
    row = run_one(RunSpec(Config(), stabilization, (('q_diag', (0.0,) * 5),), duration_s=SHORT))
    assert row['balanced'] == 0.0 and row['error']


def test_every_core_and_one_process_give_the_same_rows(stabilization: Scenario) -> None:
    specs = [RunSpec(Config(), stabilization, (('alpha', a), ('effects.pendulum_noise_counts',
                                                               0.5)), duration_s=SHORT)
             for a in (0.3, 0.6, 0.9)]
    with Engine(1) as one, Engine(2) as two:
        # As JSON: NaN (no window) compares equal to itself there, and floats keep all digits.
        assert json.dumps(one.map(specs)) == json.dumps(two.map(specs))


def test_the_engine_maps_any_picklable_function_in_order() -> None:
    items = [16.0, 1.0, 9.0, 4.0]
    calls: list[tuple[int, int]] = []
    with Engine(1) as one, Engine(2) as two:
        assert one.run(math.sqrt, items) == [4.0, 1.0, 3.0, 2.0]
        assert two.run(math.sqrt, items, lambda done, total: calls.append((done, total))) \
            == [4.0, 1.0, 3.0, 2.0]
        # In the pool's processes, with their environment.
        assert two.run(os.getenv, list(WORKER_ENVIRON)) == list(WORKER_ENVIRON.values())
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]


def test_a_spec_gives_its_labels_then_its_last_overrides(stabilization: Scenario) -> None:
    spec = RunSpec(Config(), stabilization, (('alpha', 0.3), ('alpha', 0.5), ('label', 'o')),
                   labels=(('label', 'run'),))
    assert (spec.get('alpha'), spec.get('label'), spec.get('k_sw', 1.0)) == (0.5, 'run', 1.0)


@pytest.mark.skipif(not Path('/proc/self/task').is_dir(), reason='needs /proc')
def test_the_pools_processes_start_with_one_blas_thread(stabilization: Scenario) -> None:
    specs = [RunSpec(Config(), stabilization, (('alpha', a),), duration_s=SHORT)
             for a in (0.3, 0.9)]
    before = {name: os.environ.get(name) for name in WORKER_ENVIRON}
    with Engine(2) as engine:
        engine.map(specs)
        workers = multiprocessing.active_children()
        assert len(workers) == 2
        for worker in workers:
            environ = Path(f'/proc/{worker.pid}/environ').read_bytes().split(b'\0')
            assert b'OPENBLAS_NUM_THREADS=1' in environ
            # numpy and scipy are loaded and have made the designs' calls: an OpenBLAS
            # without the limit would have started a thread per further core by now.
            assert len(os.listdir(f'/proc/{worker.pid}/task')) == 1
    assert {name: os.environ.get(name) for name in WORKER_ENVIRON} == before


def test_sweep_writes_the_table_and_figures(tmp_path: Path) -> None:
    code = sweep.main(['--grid', 'alpha=0.3,0.9', '--grid', 'k_sw=0.5,2', '--duration',
                       str(SHORT), '--out', str(tmp_path), '--workers', '1'])
    assert code == 0
    rows = _table(tmp_path / 'sweep.csv')
    assert [(r['alpha'], r['k_sw']) for r in rows] == [('0.3', '0.5'), ('0.3', '2'),
                                                       ('0.9', '0.5'), ('0.9', '2')]
    assert all(r['balanced'] == '1.0' for r in rows)
    for name in ('heatmap_iae_x.png', 'heatmap_iac.png', 'heatmap_balanced.png'):
        assert (tmp_path / name).stat().st_size > 1000


def test_a_monte_carlo_sweep_draws_a_balance_share_figure(tmp_path: Path) -> None:
    code = sweep.main(['--sample', 'effects.tip_mass_kg=uniform:0:0.2', '--samples', '3',
                       '--controller', 'ilqr', '--duration', str(SHORT), '--out',
                       str(tmp_path), '--workers', '1'])
    assert code == 0
    assert len(_table(tmp_path / 'sweep.csv')) == 3
    assert (tmp_path / 'balance_share.png').is_file()


def test_the_dask_cluster_gives_the_local_rows_exactly(tmp_path: Path) -> None:
    distributed = pytest.importorskip('distributed')
    args = ['--grid', 'alpha=0.4,0.8', '--sample', 'effects.drive_lag_s=uniform:0:0.01',
            '--samples', '2', '--duration', str(SHORT), '--no-figures']
    assert sweep.main([*args, '--out', str(tmp_path / 'local')]) == 0
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        assert sweep.main([*args, '--out', str(tmp_path / 'dask'), '--scheduler',
                           cluster.scheduler_address]) == 0
    assert _table(tmp_path / 'dask' / 'sweep.csv') == _table(tmp_path / 'local' / 'sweep.csv')


def test_without_dask_the_scheduler_path_says_what_is_missing(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, 'distributed', None)
    with pytest.raises(ConfigError, match='needs the dask distributed package'):
        engine_module.Engine(scheduler='tcp://127.0.0.1:1')


@pytest.mark.parametrize(('argv', 'message'), [
    (['--grid', 'alpah=1'], "unknown parameter 'alpah'"),
    (['nowhere'], "scenario 'nowhere' is not defined"),
    (['--grid', 'alpha=1.5', '--duration', '0.1'], 'alpha = 1.5 must be < 1'),
    (['--window', '5:1'], 'START < END'),
])
def test_bad_sweeps_exit_2_with_the_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           argv: list[str], message: str) -> None:
    code = sweep.main([*argv, '--out', str(tmp_path), '--workers', '1'])
    assert code == 2
    assert message in capsys.readouterr().err
