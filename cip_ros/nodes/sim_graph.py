"""sim_graph: the five loop nodes in one process on one EventsExecutor.

The fast layout for small machines: the same nodes as the separate executables,
with the same parameters (``--params-file``, ``-p``). Under ``mode: lockstep`` the
four loop nodes get ``use_sim_time``. The process ends when the plant's scenario
has run out.

    sim_graph [--record] --ros-args --params-file config/cip_ros.yaml -p bag_path:=run1

``--record`` adds the recorder node to the process, and the plant then waits for
it before the first sample.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import sys
from typing import Any

from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future

from cip_ros.nodes.common import spin_nodes, STEADY_CLOCK
from cip_ros.nodes.controller import ControllerNode
from cip_ros.nodes.encoder_driver import EncoderDriver
from cip_ros.nodes.plant_sim import PlantSim
from cip_ros.nodes.recorder import Recorder
from cip_ros.nodes.state_estimator import StateEstimator
from cip_ros.nodes.stepper_driver import StepperDriverNode

LOOP_NODES: tuple[Callable[..., Node], ...] = (EncoderDriver, StateEstimator, ControllerNode,
                                               StepperDriverNode)


def graph_factories(extra: Sequence[Callable[[bool], Node]] = (),
                    plant_overrides: Sequence[Parameter[Any]] = (),
                    created: list[Node] | None = None) -> list[Callable[[], Node]]:
    """Factories of plant_sim, the four loop nodes and ``extra`` (given use_sim_time).

    Each node is appended to ``created`` (when given) as it is made, in this order,
    so a caller can reach the running nodes (``created[0]`` is the plant).
    """
    nodes = created if created is not None else []

    def keep(node: Node) -> Node:
        nodes.append(node)
        return node

    def sim_time() -> bool:
        plant = nodes[0]
        assert isinstance(plant, PlantSim)
        return plant.mode == 'lockstep'

    def loop_node(cls: Callable[..., Node]) -> Callable[[], Node]:
        return lambda: keep(cls(parameter_overrides=[Parameter('use_sim_time',
                                                               value=sim_time())]))

    def extra_node(make: Callable[[bool], Node]) -> Callable[[], Node]:
        return lambda: keep(make(sim_time()))

    return [lambda: keep(PlantSim(parameter_overrides=list(plant_overrides))),
            *(loop_node(c) for c in LOOP_NODES), *(extra_node(e) for e in extra)]


DRAIN_S = 0.3
"""How long the graph keeps spinning after the last sample, so the last messages
reach the recorder (s)."""


def plant_finished(nodes: Sequence[Node]) -> Future[bool]:
    """A future that completes DRAIN_S after the plant's run is over, with its result.

    False (a stalled lock-step run) makes ``spin_nodes`` return a non-zero exit code.
    """
    plant = nodes[0]
    assert isinstance(plant, PlantSim)
    drained: Future[bool] = Future()

    def start_drain(finished: Future[bool]) -> None:
        def done() -> None:
            timer.cancel()
            drained.set_result(bool(finished.result()))
        timer = plant.create_timer(DRAIN_S, done, clock=STEADY_CLOCK)

    plant.finished.add_done_callback(start_drain)
    return drained


def recorder_factory(sim_time: bool) -> Node:
    """The recorder node of a composed graph."""
    return Recorder(parameter_overrides=[Parameter('use_sim_time', value=sim_time)])


def main(args: list[str] | None = None) -> int:
    """Run the composed graph (with ``--record``, and the recorder) until the scenario ends."""
    argv = list(sys.argv if args is None else args)
    ros_start = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    record = '--record' in argv[:ros_start]
    if record:
        argv.remove('--record')
        factories = graph_factories([recorder_factory],
                                    [Parameter('wait_for_subscribers', value=2)])
    else:
        factories = graph_factories()
    return spin_nodes(factories, argv, until=plant_finished, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
