"""The launch files' logic, through stand-ins for the launch packages (not on PyPI).

``launch`` and ``launch_ros`` are replaced by recorders of what the launch file asks for,
so the test sees every node, its parameters, and the event handlers, as ``ros2 launch``
would get them; the rules themselves are those of cip_ros.graph.description, which the
composed executables and the tests' process starter use too.
"""

from __future__ import annotations

from collections.abc import Iterator
import importlib
from pathlib import Path
import runpy
import sys
import types
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]


class Recorded:
    """A launch action or event: its kind and its arguments."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args
        self.kwargs = kwargs

    def __getattr__(self, name: str) -> Any:
        return self.kwargs[name]


def _kind(name: str) -> type:
    return type(name, (Recorded,), {})


class LaunchConfiguration:
    def __init__(self, name: str) -> None:
        self.name = name

    def perform(self, context: dict[str, str]) -> str:
        return context[self.name]


@pytest.fixture
def launching(monkeypatch: pytest.MonkeyPatch) -> Iterator[types.ModuleType]:
    """cip_ros.ros.launching over stand-in launch packages."""
    fakes = {
        'launch': {'LaunchDescription': _kind('LaunchDescription')},
        'launch.actions': {n: _kind(n) for n in ('DeclareLaunchArgument', 'EmitEvent',
                                                 'OpaqueFunction', 'RegisterEventHandler')},
        'launch.event_handlers': {'OnProcessExit': _kind('OnProcessExit')},
        'launch.events': {'Shutdown': _kind('Shutdown'),
                          'matches_action': lambda action: ('matches', action)},
        'launch.substitutions': {'LaunchConfiguration': LaunchConfiguration},
        'launch_ros': {}, 'launch_ros.actions': {'Node': _kind('Node'),
                                                 'LifecycleNode': _kind('LifecycleNode')},
        'launch_ros.event_handlers': {'OnStateTransition': _kind('OnStateTransition')},
        'launch_ros.events': {}, 'launch_ros.events.lifecycle': {'ChangeState': _kind(
            'ChangeState')},
    }
    for name, attributes in fakes.items():
        module = types.ModuleType(name)
        module.__dict__.update(attributes)
        monkeypatch.setitem(sys.modules, name, module)
    import ament_index_python.packages as packages
    monkeypatch.setattr(packages, 'get_package_share_directory', lambda name: str(ROOT))
    monkeypatch.delitem(sys.modules, 'cip_ros.ros.launching', raising=False)
    yield importlib.import_module('cip_ros.ros.launching')
    sys.modules.pop('cip_ros.ros.launching', None)


def _resolve(description: Any, **given: str) -> list[Any]:
    """The actions of a launch description for arguments ``given`` (defaults otherwise)."""
    entities = description.args[0]
    declared = {e.args[0]: e for e in entities if type(e).__name__ == 'DeclareLaunchArgument'}
    context = {name: given.get(name, arg.kwargs['default_value'])
               for name, arg in declared.items()}
    opaque = next(e for e in entities if type(e).__name__ == 'OpaqueFunction')
    return list(opaque.kwargs['function'](context))


def _nodes(actions: list[Any]) -> dict[str, Any]:
    return {a.kwargs['name']: a for a in actions if type(a).__name__ in ('Node', 'LifecycleNode')
            and a.kwargs.get('package') == 'cip_ros'}


def test_every_argument_has_a_description_and_the_choices_are_declared(
        launching: types.ModuleType) -> None:
    for rig in (False, True):
        declared = [e for e in launching.launch_description(rig).args[0]
                    if type(e).__name__ == 'DeclareLaunchArgument']
        assert all(d.kwargs['description'] for d in declared)
        choices = {d.args[0]: d.kwargs.get('choices') for d in declared}
        assert choices['mode'] == ['lockstep', 'realtime', '']
        assert choices['controller_type'] == ['ilqr', 'smc', '']
        assert choices['record'] == ['true', 'false']
        assert ('port' in choices) is rig and ('sim' in choices) is not rig


def test_the_parameters_file_decides_unless_an_argument_is_given(
        launching: types.ModuleType) -> None:
    nodes = _nodes(_resolve(launching.launch_description(False), params_file='rig.yaml'))
    assert list(nodes) == ['plant_sim', 'encoder_driver', 'state_estimator', 'controller',
                           'stepper_driver']
    for node in nodes.values():
        assert node.kwargs['parameters'] == ['rig.yaml', {}]  # nothing over the file
        assert node.kwargs['namespace'] == '/cip'
    nodes = _nodes(_resolve(launching.launch_description(False), params_file='rig.yaml',
                            alpha='0.3', scenario='disturbance', namespace='/rig2'))
    for node in nodes.values():
        assert node.kwargs['parameters'] == ['rig.yaml', {'alpha': 0.3,
                                                          'scenario': 'disturbance'}]
        assert node.kwargs['namespace'] == '/rig2'


def test_the_scenario_ends_the_launch_and_recording_adds_the_recorder(
        launching: types.ModuleType) -> None:
    actions = _resolve(launching.launch_description(False), record='true', bag_path='run1')
    nodes = _nodes(actions)
    assert nodes['recorder'].kwargs['parameters'][1]['recorder.bag_path'] == 'run1'
    assert nodes['plant_sim'].kwargs['parameters'][1]['sim.wait_for_subscribers'] == 2
    handler = next(a for a in actions if type(a).__name__ == 'RegisterEventHandler')
    on_exit = handler.args[0]
    assert on_exit.kwargs['target_action'] is nodes['plant_sim']
    assert type(on_exit.kwargs['on_exit'][0].kwargs['event']).__name__ == 'Shutdown'


def test_a_rig_runs_the_bridge_in_real_time_whatever_the_file_says(
        launching: types.ModuleType) -> None:
    actions = _resolve(launching.launch_description(True), mode='lockstep',
                       port='/dev/ttyACM1', enclave='/cip')
    nodes = _nodes(actions)
    assert 'plant_sim' not in nodes
    assert type(nodes['rig_bridge']).__name__ == 'LifecycleNode'
    for node in nodes.values():
        overrides = node.kwargs['parameters'][1]
        assert overrides['mode'] == 'realtime' and overrides['rig.port'] == '/dev/ttyACM1'
        assert node.kwargs['ros_arguments'] == ['--enclave', '/cip']
    kinds = [type(a).__name__ for a in actions]
    assert 'EmitEvent' in kinds and 'RegisterEventHandler' in kinds  # configure, then activate


def test_rviz_adds_robot_state_publisher_with_the_urdf(launching: types.ModuleType) -> None:
    actions = _resolve(launching.launch_description(False), rviz='true')
    publisher = next(a for a in actions if a.kwargs.get('package') == 'robot_state_publisher')
    assert '<robot name=' in publisher.kwargs['parameters'][0]['robot_description']
    assert any(a.kwargs.get('package') == 'rviz2' for a in actions)


@pytest.mark.parametrize(('given', 'sim_time'), [
    ({}, True),  # the file's mode: lockstep
    ({'mode': 'realtime'}, False), ({'mode': 'lockstep'}, True)])
def test_rviz_and_robot_state_publisher_follow_the_graphs_clock(
        launching: types.ModuleType, given: dict[str, str], sim_time: bool) -> None:
    actions = _resolve(launching.launch_description(False), rviz='true',
                       params_file=str(ROOT / 'config' / 'cip_ros.yaml'), **given)
    for package in ('robot_state_publisher', 'rviz2'):
        action = next(a for a in actions if a.kwargs.get('package') == package)
        assert action.kwargs['parameters'][0]['use_sim_time'] is sim_time, package
    rig = _resolve(launching.launch_description(True), rviz='true',
                   params_file=str(ROOT / 'config' / 'cip_ros.yaml'))
    rviz = next(a for a in rig if a.kwargs.get('package') == 'rviz2')
    assert rviz.kwargs['parameters'][0]['use_sim_time'] is False  # a rig: wall clock


def test_a_namespace_moves_every_node_and_the_rviz_topics(launching: types.ModuleType) -> None:
    actions = _resolve(launching.launch_description(False), rviz='true', record='true',
                       namespace='/rig2')
    for action in actions:
        if type(action).__name__ in ('Node', 'LifecycleNode'):
            assert action.kwargs['namespace'] == '/rig2', action.kwargs.get('name')
    rviz = next(a for a in actions if a.kwargs.get('package') == 'rviz2')
    config = Path(rviz.kwargs['arguments'][1]).read_text()
    assert '/rig2/robot_description' in config and '/cip/' not in config


def test_any_parameter_can_be_given_by_a_file_or_ros_args(launching: types.ModuleType) -> None:
    nodes = _nodes(_resolve(launching.launch_description(False), params_file='base.yaml',
                            overrides_file='mine.yaml', alpha='0.3',
                            ros_args='-p k_sw:=2.0 --log-level debug'))
    for node in nodes.values():
        assert node.kwargs['parameters'] == ['base.yaml', 'mine.yaml', {'alpha': 0.3}]
        assert node.kwargs['ros_arguments'] == ['-p', 'k_sw:=2.0', '--log-level', 'debug']


@pytest.mark.parametrize(('name', 'rig'), [('cip_ros.launch.py', False), ('rig.launch.py', True)])
def test_the_launch_files_are_the_thin_wrappers(launching: types.ModuleType, name: str,
                                                rig: bool) -> None:
    module = runpy.run_path(str(ROOT / 'launch' / name))
    description = module['generate_launch_description']()
    names = [e.args[0] for e in description.args[0]
             if type(e).__name__ == 'DeclareLaunchArgument']
    assert ('port' in names) is rig


def test_realtime_priority_reaches_every_node_and_a_bad_one_is_named(
        launching: types.ModuleType) -> None:
    for rig in (False, True):
        nodes = _nodes(_resolve(launching.launch_description(rig), realtime_priority='40'))
        assert nodes and all(n.kwargs['parameters'][-1]['realtime.priority'] == 40
                             for n in nodes.values())
    with pytest.raises(ValueError, match=r"realtime_priority = '99' must be a whole number "
                                         r'0-98'):
        _resolve(launching.launch_description(False), realtime_priority='99')
