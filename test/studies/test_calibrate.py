"""Calibration: it finds known parameters again, and writes parameters files that load.

The recovery test makes its own "paper": the numbers of short runs of a plant with known
effects, then fits those effects from a wrong start within bounds. Ideal sensors keep the
runs smooth in the parameters, so the fit must land close to the truth.
"""

from __future__ import annotations

from dataclasses import replace
import json
from pathlib import Path

import pytest

from cip_ros.core.config import Config, load_config
from cip_ros.core.scenarios import config_dir, load_scenarios
from cip_ros.studies.calibration import (
    Bound,
    calibrate,
    Experiment,
    paper_targets,
    PERTURBATION_RAD,
    Score,
    Setup,
    Target,
)
from cip_ros.studies.engine import Engine, run_one, RunSpec
from cip_ros.tools import calibrate as tool

TRUTH = {'effects.tip_mass_kg': 0.06, 'plant.damping_n_m_s': 0.004}
EXPERIMENTS = (Experiment('ilqr', 'stabilization', 'ilqr', 0.7, 3.0),
               Experiment('smc_0.5', 'stabilization', 'smc', 0.5, 3.0))


def _synthetic_setup() -> Setup:
    scenarios = load_scenarios()
    targets = []
    for e in EXPERIMENTS:
        row = run_one(RunSpec(Config(), scenarios[e.scenario],
                              (*TRUTH.items(), ('controller_type', e.controller_type),
                               ('alpha', e.alpha)), 'ideal', e.duration_s))
        targets += [Target(e.key, m, row[m]) for m in ('iae_x', 'iae_theta', 'iac')]
    bounds = (Bound('effects.tip_mass_kg', 0.0, 0.15, 'test'),
              Bound('plant.damping_n_m_s', 0.0, 0.01, 'test'))
    return Setup(Config(), scenarios, EXPERIMENTS, tuple(targets), bounds, sensors='ideal')


def test_calibration_recovers_known_plant_parameters() -> None:
    setup = _synthetic_setup()
    with Engine(1) as engine:
        fit, held = calibrate(setup, engine, samples=8, iterations=40, perturbations=1,
                              log=lambda m: None)
    assert held is None
    assert fit.params['effects.tip_mass_kg'] == pytest.approx(0.06, abs=0.006)
    assert fit.params['plant.damping_n_m_s'] == pytest.approx(0.004, abs=0.001)
    assert fit.score.objective < 1e-4
    assert fit.score.objective <= fit.stage1_objective


def test_a_held_out_fit_sees_only_its_own_experiments() -> None:
    setup = _synthetic_setup()
    with Engine(1) as engine:
        fit, held = calibrate(setup, engine, samples=4, iterations=3, perturbations=1,
                              held_out=('smc_0.5',), log=lambda m: None)
    assert held is not None
    assert set(held.score.values) == {t.label for t in setup.targets
                                      if t.experiment == 'ilqr'}
    assert set(fit.score.values) == {t.label for t in setup.targets}


def test_the_paper_targets_are_the_fifteen_cells_and_the_overshoot() -> None:
    targets = paper_targets()
    assert len(targets) == 16
    by_label = {t.label: t.paper for t in targets}
    assert by_label['smc alpha 0.3 IAC'] == 74.5306
    assert by_label['ilqr IAE_x'] == 1.6714
    assert by_label['ilqr step peak |x| 30-50 s'] == 0.07
    assert PERTURBATION_RAD <= 1e-8  # far below anything the rig could set by hand


def test_written_parameters_files_hold_only_what_differs_and_load_over_the_defaults(
        tmp_path: Path) -> None:
    base = load_config(config_dir() / 'cip_ros.yaml')
    fitted = {'effects.tip_mass_kg': 0.0523, 'effects.actuation_delay_samples': 2,
              'plant.damping_n_m_s': base.plant.damping_n_m_s}
    fit = tool.Fit(fitted, Score(0.0, {}, (), 0), {}, 0.0, 0, 0, 0.0)
    rig, nuts = tool.write_configs(tmp_path, base, fit)
    text = rig.read_text()
    assert 'damping_n_m_s' not in text  # the default value is not repeated
    config = load_config(rig, base)
    assert config.effects.tip_mass_kg == 0.0523
    assert config.effects.actuation_delay_samples == 2
    assert replace(config, effects=base.effects) == base
    assert load_config(nuts, base).effects == replace(base.effects, tip_mass_kg=0.0523)


def test_calibrate_runs_end_to_end_and_reports(tmp_path: Path) -> None:
    code = tool.main(['--samples', '2', '--iterations', '1', '--perturbations', '1',
                      '--final-perturbations', '1', '--duration', '1', '--workers', '1',
                      '--out', str(tmp_path / 'out'), '--config-dir', str(tmp_path / 'cfg')])
    assert code == 0
    report = (tmp_path / 'out' / 'calibration.md').read_text()
    for heading in ('## Fitted parameters', "## The paper's numbers", '## Goals',
                    '## Held-out check'):
        assert heading in report
    data = json.loads((tmp_path / 'out' / 'calibration.json').read_text())
    assert set(data['params']) == {b.name for b in tool.Setup(
        Config(), load_scenarios()).bounds}
    assert (tmp_path / 'cfg' / 'rig_like.yaml').is_file()


@pytest.mark.parametrize(('argv', 'message'), [
    (['--samples', '0'], '--samples 0 must be at least 1'),
    (['--params', '/nonexistent.yaml'], 'cannot read configuration file'),
])
def test_bad_calibrations_exit_2_with_the_reason(tmp_path: Path, argv: list[str],
                                                 message: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert tool.main([*argv, '--out', str(tmp_path)]) == 2
    assert message in capsys.readouterr().err


def test_the_shipped_rig_like_files_load_over_the_defaults() -> None:
    base = load_config(config_dir() / 'cip_ros.yaml')
    for name in ('rig_like.yaml', 'nuts_on_tip.yaml'):
        config = load_config(config_dir() / name, base)
        assert config.controller == base.controller and config.model == base.model
