"""Configuration: the paper's defaults, YAML layouts and error messages."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml

from cip_ros.core.config import Config, from_flat, load_config, parameter_specs, to_flat
from cip_ros.core.errors import ConfigError
from cip_ros.core.scenarios import config_dir, load_scenarios


def test_defaults_are_the_papers() -> None:
    c = Config()
    assert c.sample_rate_hz == 1000.0
    assert (c.model.gravity_m_s2, c.model.cart_mass_kg, c.model.pendulum_mass_kg,
            c.model.half_length_m) == (9.81, 0.8, 0.188, 0.34)
    assert c.encoder.cart_counts_per_m == 80000.0
    assert c.encoder.pendulum_counts_per_rev == 1024.0
    assert c.controller.r == 1.0
    assert c.controller.q_diag == pytest.approx([0.01 * v for v in (1, 0.1, 5, 0.2, 10)])
    assert (c.controller.k_sw, c.controller.alpha) == (1.0, 0.7)
    # The undocumented inertia is a uniform rod's.
    assert c.model.inertia_kg_m2 == pytest.approx(0.188 * 0.34**2 / 3)


def test_shipped_yaml_equals_defaults() -> None:
    loaded = load_config(config_dir() / 'cip_ros.yaml')
    flat, default = to_flat(loaded), to_flat(Config())
    assert flat.keys() == default.keys()
    for key, value in default.items():
        assert flat[key] == pytest.approx(value, rel=1e-8) if not isinstance(value, str) \
            else flat[key] == value


def test_shipped_yaml_holds_each_value_as_its_type() -> None:
    """Read as rcl reads it (plain YAML): every parameter a scalar or list of its type.

    A string YAML reads as something else ('{}' is a mapping) would turn into nested
    parameters and shift the keys after it.
    """
    document = yaml.safe_load((config_dir() / 'cip_ros.yaml').read_text())
    flat: dict[str, object] = {}

    def walk(prefix: str, node: dict[str, object]) -> None:
        for key, value in node.items():
            if isinstance(value, dict):
                walk(f'{prefix}{key}.', value)
            else:
                flat[f'{prefix}{key}'] = value
    walk('', document['/**']['ros__parameters'])
    default = to_flat(Config())
    assert flat.keys() == default.keys()
    for key, value in default.items():
        kind = float if isinstance(value, float) else type(value)
        assert isinstance(flat[key], list if kind is tuple else kind), (key, flat[key])


def test_scenarios_file() -> None:
    scenarios = load_scenarios()
    stab, dist = scenarios['stabilization'], scenarios['disturbance']
    assert tuple(stab.initial_state) == (0.036, 0.0, 0.124, 0.0)
    assert stab.duration_s == 50.0
    assert dist.disturbance(29.999) == 0.0
    assert dist.disturbance(30.0) == 0.08
    assert dist.disturbance(60.0) == 0.0
    assert dist.disturbance(80.0) == pytest.approx(0.08 * math.sin(8.0))
    assert dist.disturbance.windows() == [(30.0, 50.0), (70.0, 90.0)]


@pytest.mark.parametrize(('values', 'message'), [
    ({'alpha': 1.5}, 'alpha = 1.5 must be < 1'),
    ({'alpha': 0.0}, 'alpha = 0.0 must be > 0'),
    ({'k_sw': 0}, 'k_sw = 0 must be >= 0.001'),
    ({'r': -1.0}, 'r = -1.0 must be >= 1e-06'),
    ({'q_diag': [1, 2, 3]}, 'q_diag = [1, 2, 3] has 3 entries; it needs exactly 5'),
    ({'q_diag': [1, 2, -3, 0, 0]}, 'q_diag[2] = -3 must be >= 0'),
    ({'model.half_length_m': 0.0}, 'model.half_length_m = 0.0 must be > 0'),
    ({'plant.pendulum_mass_kg': float('nan')}, 'plant.pendulum_mass_kg = nan is not finite'),
    ({'controller_type': 'pid'}, "controller_type = 'pid' is not one of ilqr, smc"),
    ({'alpha': 'high'}, "alpha = 'high' is not a number"),
    ({'no_such': 1}, "unknown parameter 'no_such'"),
])
def test_invalid_values_name_parameter_value_and_limit(values: dict[str, object],
                                                       message: str) -> None:
    with pytest.raises(ConfigError) as err:
        from_flat(values)
    assert message in str(err.value)


def test_plain_and_ros_layouts(tmp_path: Path) -> None:
    ros = tmp_path / 'ros.yaml'
    ros.write_text('/**:\n  ros__parameters:\n    alpha: 0.5\n    plant:\n'
                   '      pendulum_mass_kg: 0.25\n')
    plain = tmp_path / 'plain.yaml'
    plain.write_text('alpha: 0.5\nplant: {pendulum_mass_kg: 0.25}\n')
    for path in (ros, plain):
        c = load_config(path)
        assert c.controller.alpha == 0.5
        assert c.plant.pendulum_mass_kg == 0.25
        assert c.model.pendulum_mass_kg == 0.188  # model and plant are separate


def test_bad_file_names_file_and_parameter(tmp_path: Path) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    k_sw: -2.0\n')
    with pytest.raises(ConfigError, match=r'bad.yaml: k_sw = -2.0 must be >= 0.001'):
        load_config(bad)
    broken = tmp_path / 'broken.yaml'
    broken.write_text('alpha: [0.5\n')
    with pytest.raises(ConfigError, match='not valid YAML'):
        load_config(broken)
    with pytest.raises(ConfigError, match='cannot read'):
        load_config(tmp_path / 'missing.yaml')


def test_specs_carry_units_and_ranges() -> None:
    specs = {s.name: s for s in parameter_specs('controller', 'model')}
    assert specs['alpha'].low == 0.0 and specs['alpha'].high == 1.0
    assert specs['alpha'].low_open and specs['alpha'].high_open
    assert specs['model.half_length_m'].units == 'm'
    with pytest.raises(ConfigError, match='unknown configuration section'):
        parameter_specs('nope')
