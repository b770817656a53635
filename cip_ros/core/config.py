"""Validated configuration of the rig, the plant simulation and the controllers.

One set of frozen dataclasses describes everything; each field carries its units,
a description and its valid range in ``metadata``. The same metadata drives the
validation here and the ROS parameter descriptors of the nodes, so a limit is
written once.

The YAML layout is a ROS 2 parameters file (``/**: ros__parameters:``) so one file
serves ``--params-file`` and the offline runner alike. Controller fields sit at the
top level (``alpha``, ``k_sw``, ...), so ``-p alpha:=0.7`` works; the other sections
are nested (``model.half_length_m``).
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Any, NamedTuple

import yaml

from cip_ros.core.errors import ConfigError


def _param(
    default: Any,
    units: str,
    description: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
) -> Any:
    """Declare a configuration field with its units and valid range."""
    meta = {
        'units': units,
        'description': description,
        'low': low,
        'high': high,
        'low_open': low_open,
        'high_open': high_open,
        'choices': choices,
        'length': length,
    }
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class PhysicalParameters:
    """Physical parameters of the cart and pendulum (paper, Section IV).

    The paper gives g, m_c, m_p and L. It leaves out I and k_d: the defaults treat
    the pendulum as a uniform rod (I = m_p L^2 / 3 about its centre of mass) with a
    ball-bearing pivot whose damping gives a damping ratio of about 0.4 % on the
    hanging pendulum. m_c does not enter the acceleration-input model (the stepper
    imposes the cart's motion); it is kept for completeness.
    """

    gravity_m_s2: float = _param(9.81, 'm/s^2', 'Acceleration of gravity g', low=0.0,
                                 low_open=True)
    cart_mass_kg: float = _param(0.8, 'kg', 'Cart mass m_c (not used by the '
                                 'acceleration-input model)', low=0.0, low_open=True)
    pendulum_mass_kg: float = _param(0.188, 'kg', 'Pendulum mass m_p', low=0.0,
                                     low_open=True)
    half_length_m: float = _param(0.34, 'm', 'Pivot to centre of mass L (half-length)',
                                  low=0.0, low_open=True)
    inertia_kg_m2: float = _param(0.188 * 0.34**2 / 3.0, 'kg m^2',
                                  'Pendulum inertia I about its centre of mass', low=0.0,
                                  low_open=True)
    damping_n_m_s: float = _param(0.001, 'N m s/rad', 'Viscous pivot damping k_d',
                                  low=0.0)

    @property
    def pivot_inertia_kg_m2(self) -> float:
        """Inertia about the pivot, J = I + m_p L^2 (kg m^2)."""
        return self.inertia_kg_m2 + self.pendulum_mass_kg * self.half_length_m**2


@dataclass(frozen=True)
class ControllerConfig:
    """Controller choice and tuning (paper, Table I)."""

    controller_type: str = _param('smc', '', 'ilqr: integral LQR, eq. (21); smc: integral '
                                  'sliding mode, eq. (17)', choices=('ilqr', 'smc'))
    q_diag: tuple[float, ...] = _param(
        (0.01, 0.001, 0.05, 0.002, 0.1), 'mixed',
        'Diagonal of Q for [x, x_dot, theta, theta_dot, int x], eq. (15)', low=0.0,
        length=5)
    r: float = _param(1.0, '(m/s^2)^-2', 'Control weight R, eq. (15)', low=0.0,
                      low_open=True)
    k_sw: float = _param(1.0, 'm/s^2', 'Reaching-law gain k_sw, eq. (16)', low=0.0,
                         low_open=True)
    alpha: float = _param(0.7, '', 'Reaching-law power alpha, eq. (16)', low=0.0,
                          high=1.0, low_open=True, high_open=True)


@dataclass(frozen=True)
class EncoderConfig:
    """Encoder resolutions (paper, Section IV)."""

    cart_counts_per_m: float = _param(80000.0, 'counts/m', 'Cart encoder (RLC2HD) '
                                      'resolution', low=0.0, low_open=True)
    pendulum_counts_per_rev: float = _param(1024.0, 'counts/rev', 'Pendulum encoder '
                                            '(RMB28AC) resolution', low=0.0,
                                            low_open=True)


@dataclass(frozen=True)
class StepperConfig:
    """Stepper motor, microstep driver and belt.

    Not in the paper; defaults for a 1.8 deg motor (Sanyo Denki 103H7123) at
    16 microsteps on a 20-tooth GT2 pulley: 3200 microsteps per 40 mm, i.e.
    80000 microsteps/m (12.5 um, the cart encoder's resolution). 1 m/s is 1500 rpm,
    where a NEMA 23 motor still has useful torque; 20 m/s^2 needs about 16 N on a
    0.8 kg cart, 0.1 N m at the pulley, far below the motor's holding torque.
    """

    microsteps_per_m: float = _param(80000.0, 'microsteps/m', 'Microsteps per metre of '
                                     'cart travel', low=0.0, low_open=True)
    max_velocity_m_s: float = _param(1.0, 'm/s', 'Step-rate limit as cart speed', low=0.0,
                                     low_open=True)
    max_acceleration_m_s2: float = _param(20.0, 'm/s^2', 'Acceleration limit', low=0.0,
                                          low_open=True)


@dataclass(frozen=True)
class EstimatorConfig:
    """State estimator from quantised encoder positions.

    Kalman tuning: the stepper imposes the applied acceleration, so the cart's
    unmodelled acceleration is small (0.02 m/s^2, of the order of one microstep of
    rounding per sample). The pendulum's is taken as about 10 % of the gravity and
    input terms near balance (|theta| ~ 0.01 rad, |u| ~ 0.5 m/s^2): 0.1 rad/s^2,
    room for a model error like the paper's nuts on the tip.
    """

    estimator_type: str = _param('kalman', '', 'kalman: steady-state Kalman filter with '
                                 'the known acceleration input; difference: filtered '
                                 'finite differences', choices=('kalman', 'difference'))
    cart_accel_noise_m_s2: float = _param(0.02, 'm/s^2', 'Kalman process noise: std of '
                                          'unmodelled cart acceleration', low=0.0,
                                          low_open=True)
    pendulum_accel_noise_rad_s2: float = _param(0.1, 'rad/s^2', 'Kalman process noise: '
                                                'std of unmodelled angular acceleration',
                                                low=0.0, low_open=True)
    difference_cutoff_hz: float = _param(30.0, 'Hz', 'Low-pass cutoff of the '
                                         'difference estimator', low=0.0, low_open=True)


@dataclass(frozen=True)
class Config:
    """Everything a run needs but the scenario."""

    sample_rate_hz: float = _param(1000.0, 'Hz', 'Loop rate (paper: 0.001 s sampling)',
                                   low=1.0, high=10000.0)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    model: PhysicalParameters = field(default_factory=PhysicalParameters)
    plant: PhysicalParameters = field(default_factory=PhysicalParameters)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    stepper: StepperConfig = field(default_factory=StepperConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    @property
    def dt_s(self) -> float:
        """Sample time (s)."""
        return 1.0 / self.sample_rate_hz


# Sections of Config and the prefix of their parameter names ('' = top level).
SECTIONS: dict[str, str] = {
    'controller': '',
    'model': 'model.',
    'plant': 'plant.',
    'encoder': 'encoder.',
    'stepper': 'stepper.',
    'estimator': 'estimator.',
}


class ParameterSpec(NamedTuple):
    """One flat configuration parameter, as a node declares it."""

    name: str
    default: Any
    units: str
    description: str
    low: float | None
    high: float | None
    low_open: bool
    high_open: bool
    choices: tuple[str, ...] | None
    length: int | None


def _field_specs(cls: type, prefix: str) -> list[ParameterSpec]:
    specs = []
    instance = cls()
    for f in dataclasses.fields(cls):
        if 'units' not in f.metadata:
            continue
        m = f.metadata
        specs.append(ParameterSpec(prefix + f.name, getattr(instance, f.name), m['units'],
                                   m['description'], m['low'], m['high'], m['low_open'],
                                   m['high_open'], m['choices'], m['length']))
    return specs


def parameter_specs(*sections: str) -> list[ParameterSpec]:
    """Flat parameter specs of the named sections ('top' is ``sample_rate_hz``)."""
    out: list[ParameterSpec] = []
    for section in sections:
        if section == 'top':
            out.extend(_field_specs(Config, ''))
            continue
        if section not in SECTIONS:
            raise ConfigError(f'unknown configuration section {section!r}; '
                              f'known: {", ".join(SECTIONS)}')
        cls = type(getattr(Config(), section))
        out.extend(_field_specs(cls, SECTIONS[section]))
    return out


def check_value(spec: ParameterSpec, value: Any) -> Any:
    """Return ``value`` converted to the spec's type, or raise ConfigError.

    The message names the parameter, the value and the limit it breaks.
    """
    name = spec.name
    if spec.choices is not None:
        if not isinstance(value, str) or value not in spec.choices:
            raise ConfigError(f'{name} = {value!r} is not one of {", ".join(spec.choices)}')
        return value
    if spec.length is not None:
        if isinstance(value, (str, bytes)) or not hasattr(value, '__len__'):
            raise ConfigError(f'{name} = {value!r} must be a list of {spec.length} numbers')
        if len(value) != spec.length:
            raise ConfigError(f'{name} = {list(value)!r} has {len(value)} entries; '
                              f'it needs exactly {spec.length}')
        return tuple(_check_number(spec, f'{name}[{i}]', v) for i, v in enumerate(value))
    return _check_number(spec, name, value)


def _check_number(spec: ParameterSpec, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f'{name} = {value!r} is not a number')
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(f'{name} = {value!r} is not finite')
    if spec.low is not None:
        if spec.low_open and not number > spec.low:
            raise ConfigError(f'{name} = {value!r} must be > {spec.low:g}')
        if not spec.low_open and not number >= spec.low:
            raise ConfigError(f'{name} = {value!r} must be >= {spec.low:g}')
    if spec.high is not None:
        if spec.high_open and not number < spec.high:
            raise ConfigError(f'{name} = {value!r} must be < {spec.high:g}')
        if not spec.high_open and not number <= spec.high:
            raise ConfigError(f'{name} = {value!r} must be <= {spec.high:g}')
    return number


_ALL_SPECS = {s.name: s for s in parameter_specs('top', *SECTIONS)}


def to_flat(config: Config) -> dict[str, Any]:
    """Flatten a Config into ROS-style parameter names and values."""
    flat: dict[str, Any] = {'sample_rate_hz': config.sample_rate_hz}
    for section, prefix in SECTIONS.items():
        for key, value in dataclasses.asdict(getattr(config, section)).items():
            flat[prefix + key] = value
    return flat


def _locations() -> dict[str, tuple[str | None, str]]:
    """Map each flat name to (section or None for top level, field name)."""
    where: dict[str, tuple[str | None, str]] = {'sample_rate_hz': (None, 'sample_rate_hz')}
    for section, prefix in SECTIONS.items():
        for f in dataclasses.fields(type(getattr(Config(), section))):
            where[prefix + f.name] = (section, f.name)
    return where


_LOCATIONS = _locations()


def from_flat(values: Mapping[str, Any], base: Config | None = None,
              *, ignore_unknown: bool = False) -> Config:
    """Build a validated Config from flat parameter names, over ``base``.

    Raises
    ------
    ConfigError
        On an unknown name (unless ``ignore_unknown``) or an invalid value.
    """
    base = base or Config()
    sections: dict[str, dict[str, Any]] = {}
    top: dict[str, Any] = {}
    for name, value in values.items():
        if name not in _LOCATIONS:
            if ignore_unknown:
                continue
            raise ConfigError(f'unknown parameter {name!r}')
        checked = check_value(_ALL_SPECS[name], value)
        section, key = _LOCATIONS[name]
        if section is None:
            top[key] = checked
        else:
            sections.setdefault(section, {})[key] = checked
    replaced = {s: dataclasses.replace(getattr(base, s), **u) for s, u in sections.items()}
    return dataclasses.replace(base, **top, **replaced)


def _flatten(tree: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f'{prefix}{key}.'))
        else:
            flat[f'{prefix}{key}'] = value
    return flat


def ros_parameters(document: Mapping[str, Any], node_name: str | None = None) -> dict[str, Any]:
    """Flat parameters of a ROS 2 parameters-file document.

    Blocks apply in file order, as rcl applies them: ``/**`` and the block of
    ``node_name`` (with or without a leading slash).
    """
    flat: dict[str, Any] = {}
    for key, block in document.items():
        names = {'/**', node_name, f'/{node_name}'} if node_name else {'/**'}
        if key not in names:
            continue
        if not isinstance(block, Mapping) or 'ros__parameters' not in block:
            raise ConfigError(f'block {key!r} has no ros__parameters mapping')
        flat.update(_flatten(block['ros__parameters']))
    return flat


def read_yaml(path: Path, what: str) -> Any:
    """Parse a YAML file; ConfigError names the file and what it was meant to be."""
    try:
        return yaml.safe_load(path.read_text())
    except OSError as err:
        raise ConfigError(f'cannot read {what} {path}: {err}') from err
    except yaml.YAMLError as err:
        raise ConfigError(f'{what} {path} is not valid YAML: {err}') from err


def load_config(path: str | Path, base: Config | None = None) -> Config:
    """Load a Config from a ROS 2 parameters file or a plain nested YAML mapping."""
    path = Path(path)
    document = read_yaml(path, 'configuration file')
    if document is None:
        return base or Config()
    if not isinstance(document, Mapping):
        raise ConfigError(f'configuration file {path} must hold a mapping, not '
                          f'{type(document).__name__}')
    if any(isinstance(v, Mapping) and 'ros__parameters' in v for v in document.values()):
        flat = ros_parameters(document)
    else:
        flat = _flatten(document)
    try:
        return from_flat(flat, base)
    except ConfigError as err:
        raise ConfigError(f'{path}: {err}') from err
