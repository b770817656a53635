"""What the graph runs, from a handful of arguments (the launch file's).

Rules, the same for ``ros2 launch``, the composed executables and the tests:

- The parameters file comes first; a launch argument (``mode``, ``controller_type``,
  ``alpha``, ``scenario``) overrides it only when it is given. An empty argument leaves
  the file's value.
- ``sim: true`` runs plant_sim; ``sim: false`` is a rig: rig_bridge stands in for the
  plant and the graph runs in real time, whatever the file says (a rig has no /clock and
  its safety checks run on the wall clock).
- ``scenario`` reaches both nodes that read it: plant_sim (initial state, duration) and
  the stepper driver (the matched disturbance it injects).
- ``record: true`` adds the recorder (``bag_path``), and the plant then waits for its
  subscription before the first sample.
- ``without`` leaves loop nodes out, for stand-ins of one's own (a controller under test,
  cip_ros.testing): the rig's stand-in and the recorder always run.
- Every node runs in ``namespace`` (default /cip).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from cip_ros.graph.topics import NAMESPACE

DEFAULT_NAMESPACE = NAMESPACE
LOOP_NODES = ('encoder_driver', 'state_estimator', 'controller', 'stepper_driver')
CLASSES = {
    'plant_sim': 'cip_ros.nodes.plant_sim:PlantSim',
    'rig_bridge': 'cip_ros.nodes.rig_bridge:RigBridge',
    'encoder_driver': 'cip_ros.nodes.encoder_driver:EncoderDriver',
    'state_estimator': 'cip_ros.nodes.state_estimator:StateEstimator',
    'controller': 'cip_ros.nodes.controller:ControllerNode',
    'stepper_driver': 'cip_ros.nodes.stepper_driver:StepperDriverNode',
    'recorder': 'cip_ros.nodes.recorder:Recorder',
}
"""Each node's class, for a composed process (``module:Class``)."""
OVERRIDABLE = ('mode', 'controller_type', 'alpha', 'scenario')
"""Launch arguments that override the parameters file when given."""
CHOICES = {'mode': ('lockstep', 'realtime'), 'controller_type': ('ilqr', 'smc')}


@dataclass(frozen=True)
class GraphArguments:
    """The launch arguments; ``''`` (or None) means not given: the file decides."""

    params_file: str = ''
    namespace: str = DEFAULT_NAMESPACE
    sim: bool = True
    record: bool = False
    bag_path: str = ''
    mode: str = ''
    controller_type: str = ''
    alpha: str = ''
    scenario: str = ''
    extra: dict[str, Any] = field(default_factory=dict)
    """Further parameters for every node (``-p`` style), after the arguments above."""
    without: tuple[str, ...] = ()
    """Loop nodes (LOOP_NODES) left out of the graph."""


@dataclass(frozen=True)
class NodeLaunch:
    """One node of the graph: its executable and everything it is given."""

    name: str
    executable: str
    node_class: str
    parameters: dict[str, Any]
    """Overrides after the parameters file, in order."""


def overrides(args: GraphArguments) -> dict[str, Any]:
    """The parameters the arguments set, with their checked values."""
    out: dict[str, Any] = {}
    for name in OVERRIDABLE:
        value = getattr(args, name)
        if value in ('', None):
            continue
        if name in CHOICES and value not in CHOICES[name]:
            raise ValueError(f'{name} = {value!r} is not one of {", ".join(CHOICES[name])}')
        if name == 'alpha':
            try:
                value = float(value)
            except ValueError as err:
                raise ValueError(f'alpha = {value!r} is not a number') from err
        out[name] = value
    if not args.sim:
        out['mode'] = 'realtime'
    out.update(args.extra)
    return out


def describe(args: GraphArguments) -> list[NodeLaunch]:
    """The nodes of the graph, in start order (the stand-in for the rig first)."""
    common = overrides(args)
    device = 'plant_sim' if args.sim else 'rig_bridge'
    unknown = [n for n in args.without if n not in LOOP_NODES]
    if unknown:
        raise ValueError(f'without = {", ".join(unknown)}: only loop nodes can be left out '
                         f'({", ".join(LOOP_NODES)})')
    loop = [n for n in LOOP_NODES if n not in args.without]
    names = [device, *loop] + (['recorder'] if args.record else [])
    nodes = []
    for name in names:
        params = dict(common)
        if name == device and args.record:
            params['sim.wait_for_subscribers'] = 2
        if name == 'recorder' and args.bag_path:
            params['recorder.bag_path'] = args.bag_path
        if name == 'recorder' and not args.sim:
            params['recorder.record_ground_truth'] = False  # a rig has no ground truth
        nodes.append(NodeLaunch(name, name, CLASSES[name], params))
    return nodes


def ros_arguments(node: NodeLaunch, args: GraphArguments) -> list[str]:
    """The command line of one node process: ``--ros-args`` with namespace, file and -p."""
    out = ['--ros-args', '-r', f'__ns:={args.namespace}']
    if args.params_file:
        out += ['--params-file', args.params_file]
    for key, value in node.parameters.items():
        out += ['-p', f'{key}:={yaml_value(value)}']
    return out


def yaml_value(value: Any) -> str:
    """A parameter value as ``-p name:=VALUE`` writes it."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(yaml_value(v) for v in value) + ']'
    return str(value)


RUN_DESCRIPTION: dict[str, tuple[str, ...]] = {
    'controller': ('controller_type', 'alpha', 'k_sw', 'q_diag', 'r'),
    'plant_sim': ('mode', 'scenario', 'sample_rate_hz', 'sim.duration_s'),
    'rig_bridge': ('mode', 'sample_rate_hz', 'rig.port'),
    'state_estimator': ('estimator.estimator_type',),
    'stepper_driver': ('scenario',),
}
"""What a bag says about its run, read from the running nodes' parameters by the recorder,
whoever started it (docs/bags.md): node -> parameters. The first node that has one gives
it."""
