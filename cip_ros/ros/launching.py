"""The launch files' actions: the graph of cip_ros.graph.description, as launch_ros nodes.

launch/cip_ros.launch.py (the simulation, or ``sim:=false``) and launch/rig.launch.py (a
rig: the bridge configured and activated) are thin wrappers of ``launch_description``.
The rules of which node gets what live in the graph description, which the composed
executables and the tests use too; only the translation into launch actions is here.
Imported by the launch files only (it needs the ``launch`` and ``launch_ros`` packages of
a ROS installation).
"""

from __future__ import annotations

import os
import shlex
import tempfile
from typing import Any

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import matches_action, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition

from cip_ros.core.config import Config, load_config
from cip_ros.graph.description import CHOICES, DEFAULT_NAMESPACE, describe, GraphArguments
from launch import LaunchDescription  # type: ignore[attr-defined,unused-ignore]

BOOLEANS = ('sim', 'record', 'rviz')


def _share(*parts: str) -> str:
    return os.path.join(get_package_share_directory('cip_ros'), *parts)


def argument_table(rig: bool) -> list[tuple[str, str, str]]:
    """(name, default, description) of every launch argument."""
    table = [
        ('params_file', _share('config', 'cip_ros.yaml'), 'ROS parameters file: every '
         'parameter of every node (docs/parameters.md)'),
        ('overrides_file', '', 'a second parameters file, read after params_file (e.g. '
         'config/rig_like.yaml); empty: none'),
        ('ros_args', '', 'more ROS arguments for every node, as on a command line (e.g. '
         '"-p k_sw:=2.0 --log-level debug"); after the files and the arguments above'),
        ('namespace', DEFAULT_NAMESPACE, 'namespace of every node'),
        ('mode', '', 'lockstep or realtime; empty: the parameters file decides'),
        ('controller_type', '', 'ilqr or smc; empty: the parameters file decides'),
        ('alpha', '', 'reaching-law power of the SMC, 0 < alpha < 1; empty: the file decides'),
        ('scenario', '', "scenario of scenarios.yaml: plant_sim's initial state and duration, "
         'the disturbance the stepper driver injects; empty: the file decides'),
        ('realtime_priority', '', "real-time priority of every loop process's loop threads "
         '(1-98, docs/realtime.md); 0: off; empty: the parameters file decides'),
        ('record', 'false', 'true: record a bag with the recorder'),
        ('bag_path', '', 'bag folder to create when recording (empty: bags/cip_<date>_<time>)'),
        ('rviz', 'false', 'true: robot_state_publisher and RViz show the cart and pendulum'),
        ('enclave', '', 'SROS2 enclave of every node (docs/security.md); empty: no security'),
    ]
    if rig:
        table.append(('port', '', 'serial device of the rig (empty: rig.port of the file)'))
    else:
        table.append(('sim', 'true', 'true: plant_sim stands in for the rig; false: a rig '
                      '(prefer rig.launch.py, which configures and activates the bridge)'))
    return table


def declare(rig: bool) -> list[DeclareLaunchArgument]:
    """Every launch argument, with its description and, where there are, its choices."""
    out = []
    for name, default, description in argument_table(rig):
        choices = ['true', 'false'] if name in BOOLEANS else (
            [*CHOICES[name], ''] if name in CHOICES else None)
        extra: dict[str, Any] = {'choices': choices} if choices else {}
        out.append(DeclareLaunchArgument(name, default_value=default, description=description,
                                         **extra))
    return out


def graph_arguments(values: dict[str, str], rig: bool) -> GraphArguments:
    """The launch configurations as the graph description's arguments."""
    extra: dict[str, Any] = {'rig.port': values['port']} if rig and values.get('port') else {}
    if values.get('realtime_priority'):
        text = values['realtime_priority']
        if not text.isdigit() or int(text) > 98:
            raise ValueError(f'realtime_priority = {text!r} must be a whole number 0-98')
        extra['realtime.priority'] = int(text)
    return GraphArguments(
        params_file=values['params_file'], namespace=values['namespace'],
        sim=not rig and values.get('sim', 'true') == 'true', record=values['record'] == 'true',
        bag_path=values['bag_path'], mode=values['mode'],
        controller_type=values['controller_type'], alpha=values['alpha'],
        scenario=values['scenario'], extra=extra)


def graph_actions(values: dict[str, str], rig: bool) -> list[Any]:
    """The launch actions of the described graph (plus RViz when asked for)."""
    graph = graph_arguments(values, rig)
    ros_arguments = ['--enclave', values['enclave']] if values.get('enclave') else []
    ros_arguments += shlex.split(values.get('ros_args', ''))
    files = [f for f in (graph.params_file, values.get('overrides_file', '')) if f]
    actions: list[Any] = []
    for node in describe(graph):
        parameters = [*files, node.parameters]
        lifecycle = node.name == 'rig_bridge'
        action = (LifecycleNode if lifecycle else Node)(
            package='cip_ros', executable=node.executable, name=node.name,
            namespace=graph.namespace, output='screen', parameters=parameters,
            ros_arguments=ros_arguments)
        actions.append(action)
        if node.name == 'plant_sim':
            actions.append(RegisterEventHandler(OnProcessExit(
                target_action=action,
                on_exit=[EmitEvent(event=Shutdown(reason='the scenario is over'))])))
        if lifecycle:
            actions += _bring_up(action)
    if values.get('rviz') == 'true':
        actions += _visualisation(graph.namespace, sim_time=_lockstep(graph, files))
    return actions


def _lockstep(graph: GraphArguments, files: list[str]) -> bool:
    """Whether the graph runs in simulated time (its mode argument, else its files)."""
    if not graph.sim:
        return False
    if graph.mode:
        return graph.mode == 'lockstep'
    config = Config()
    for path in files:
        config = load_config(path, config)
    return config.mode == 'lockstep'


def _bring_up(bridge: Any) -> list[Any]:
    """Configure the bridge at once, and activate it once it is configured."""
    def change(transition: int) -> Any:
        return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(bridge),
                                           transition_id=transition))
    return [RegisterEventHandler(OnStateTransition(
                target_lifecycle_node=bridge, goal_state='inactive',
                entities=[change(Transition.TRANSITION_ACTIVATE)])),
            change(Transition.TRANSITION_CONFIGURE)]


def _visualisation(namespace: str, sim_time: bool) -> list[Any]:
    """robot_state_publisher and RViz in the graph's namespace and time."""
    with open(_share('urdf', 'cip_ros.urdf'), encoding='utf-8') as urdf:
        description = urdf.read()
    return [Node(package='robot_state_publisher', executable='robot_state_publisher',
                 namespace=namespace, parameters=[{'robot_description': description,
                                                   'use_sim_time': sim_time}]),
            Node(package='rviz2', executable='rviz2', namespace=namespace,
                 parameters=[{'use_sim_time': sim_time}],
                 arguments=['-d', rviz_config(namespace)])]


def rviz_config(namespace: str) -> str:
    """The RViz configuration, its topics moved from /cip to ``namespace`` (a copy)."""
    path = _share('rviz', 'cip_ros.rviz')
    if namespace.rstrip('/') == DEFAULT_NAMESPACE:
        return path
    with open(path, encoding='utf-8') as source:
        text = source.read().replace(f'{DEFAULT_NAMESPACE}/', f'{namespace.rstrip("/")}/')
    handle, copy = tempfile.mkstemp(prefix='cip_ros_', suffix='.rviz')
    with os.fdopen(handle, 'w', encoding='utf-8') as out:
        out.write(text)
    return copy


def launch_description(rig: bool) -> LaunchDescription:
    """The launch arguments, then the graph they describe (resolved at launch time)."""
    names = [name for name, _, _ in argument_table(rig)]

    def resolve(context: Any, *args: Any, **kwargs: Any) -> list[Any]:
        values = {name: LaunchConfiguration(name).perform(context) for name in names}
        return graph_actions(values, rig)

    return LaunchDescription([*declare(rig), OpaqueFunction(function=resolve)])
