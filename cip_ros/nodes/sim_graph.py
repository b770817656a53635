"""sim_graph: the five loop nodes in one process on one EventsExecutor.

The fast layout for small machines: the same nodes as the separate executables,
with the same parameters (``--params-file``, ``-p``). Under ``mode: lockstep`` the
four loop nodes get ``use_sim_time``. The process ends when the plant's scenario
has run out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future

from cip_ros.nodes.common import spin_nodes
from cip_ros.nodes.controller import ControllerNode
from cip_ros.nodes.encoder_driver import EncoderDriver
from cip_ros.nodes.plant_sim import PlantSim
from cip_ros.nodes.state_estimator import StateEstimator
from cip_ros.nodes.stepper_driver import StepperDriverNode

LOOP_NODES: tuple[Callable[..., Node], ...] = (EncoderDriver, StateEstimator, ControllerNode,
                                               StepperDriverNode)


def graph_factories(extra: Sequence[Callable[[bool], Node]] = ()) -> list[Callable[[], Node]]:
    """Factories of plant_sim, the four loop nodes and ``extra`` (given use_sim_time)."""
    holder: dict[str, PlantSim] = {}

    def plant() -> Node:
        holder['plant'] = PlantSim()
        return holder['plant']

    def loop_node(cls: Callable[..., Node]) -> Callable[[], Node]:
        def make() -> Node:
            sim_time = holder['plant'].mode == 'lockstep'
            return cls(parameter_overrides=[Parameter('use_sim_time', value=sim_time)])
        return make

    def extra_node(make: Callable[[bool], Node]) -> Callable[[], Node]:
        return lambda: make(holder['plant'].mode == 'lockstep')

    return [plant, *(loop_node(c) for c in LOOP_NODES), *(extra_node(e) for e in extra)]


def plant_finished(nodes: Sequence[Node]) -> Future[bool]:
    """The future that completes when the plant's run is over."""
    plant = nodes[0]
    assert isinstance(plant, PlantSim)
    return plant.finished


def main(args: list[str] | None = None) -> int:
    """Run the composed graph until the scenario ends."""
    return spin_nodes(graph_factories(), args, until=plant_finished)


if __name__ == '__main__':
    raise SystemExit(main())
