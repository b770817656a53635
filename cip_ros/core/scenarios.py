"""Named experiment scenarios (initial state, duration, disturbance) from YAML."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
import math
import os
from pathlib import Path
from typing import Any

from cip_ros.core.config import read_yaml
from cip_ros.core.disturbance import DisturbanceProfile
from cip_ros.core.errors import ConfigError
from cip_ros.core.records import PlantState


@dataclass(frozen=True)
class Scenario:
    """One experiment: where the rig starts, how long it runs, what disturbs it."""

    name: str
    description: str
    duration_s: float
    initial_state: PlantState
    disturbance: DisturbanceProfile


def config_dir() -> Path:
    """The folder of the packaged YAML files.

    ``CIP_ROS_CONFIG_DIR`` wins; then the source tree's ``config/``; then the
    installed ``share/cip_ros/config`` found through the ament index.
    """
    env = os.environ.get('CIP_ROS_CONFIG_DIR')
    if env:
        return Path(env)
    source = Path(__file__).resolve().parents[2] / 'config'
    if (source / 'scenarios.yaml').is_file():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('cip_ros')) / 'config'
    except (ImportError, LookupError, ValueError) as err:
        raise ConfigError(f'cannot find cip_ros config/ (set CIP_ROS_CONFIG_DIR): {err}') \
            from err


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not \
            math.isfinite(value):
        raise ConfigError(f'{name} = {value!r} is not a finite number')
    return float(value)


def scenario_from_mapping(name: str, item: Mapping[str, Any]) -> Scenario:
    """Validate one scenario entry."""
    duration = _number(f'{name}.duration_s', item.get('duration_s'))
    if not duration > 0.0:
        raise ConfigError(f'{name}.duration_s = {duration!r} must be > 0')
    x0 = item.get('initial_state')
    if not isinstance(x0, (list, tuple)) or len(x0) != 4:
        raise ConfigError(f'{name}.initial_state = {x0!r} must be 4 numbers '
                          f'[x, x_dot, theta, theta_dot]')
    state = PlantState(*(_number(f'{name}.initial_state[{i}]', v) for i, v in enumerate(x0)))
    try:
        profile = DisturbanceProfile.from_config(item.get('disturbance') or [])
    except ConfigError as err:
        raise ConfigError(f'{name}: {err}') from err
    return Scenario(name, str(item.get('description', '')), duration, state, profile)


def load_scenarios(path: str | Path | None = None) -> dict[str, Scenario]:
    """All scenarios of a YAML file (default: config/scenarios.yaml)."""
    path = Path(path) if path is not None else config_dir() / 'scenarios.yaml'
    document = read_yaml(path, 'scenarios file')
    if not isinstance(document, Mapping) or not document:
        raise ConfigError(f'scenarios file {path} must map scenario names to entries')
    scenarios = {}
    for key, item in document.items():
        name = str(key)
        if not isinstance(item, Mapping):
            raise ConfigError(f'scenarios file {path}: {name} must be a mapping with '
                              f'duration_s, initial_state and disturbance, not '
                              f'{type(item).__name__}')
        disturbance = item.get('disturbance')
        if disturbance is not None and not isinstance(disturbance, list):
            raise ConfigError(f'scenarios file {path}: {name}.disturbance must be a list of '
                              f'segments, not {type(disturbance).__name__}')
        try:
            scenarios[name] = scenario_from_mapping(name, item)
        except ConfigError as err:
            raise ConfigError(f'scenarios file {path}: {err}') from err
    return scenarios


def get_scenario(name: str, path: str | Path | None = None) -> Scenario:
    """One named scenario, with the known names in the error."""
    scenarios = load_scenarios(path)
    if name not in scenarios:
        raise ConfigError(f'scenario {name!r} is not defined; known: {", ".join(scenarios)}')
    return scenarios[name]
