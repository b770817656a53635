"""sim_graph: plant_sim and the four loop nodes in one process on one EventsExecutor.

The fast layout for small machines: the same nodes as the separate executables, from the
same graph description (cip_ros.graph.description) and parameters (``--params-file``,
``-p``). The process ends when the plant's scenario has run out (exit code 2 when the
run failed, e.g. a lock-step loop that stalled).

    sim_graph [--record] --ros-args --params-file config/cip_ros.yaml -p recorder.bag_path:=run1

``--record`` adds the recorder node to the process, and the plant then waits for it
before the first sample. ``--without controller`` (or any loop nodes, comma-separated)
leaves them out, for stand-ins of one's own in other processes (cip_ros.testing).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import importlib
import sys

from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future

from cip_ros.graph.description import describe, GraphArguments, NodeLaunch
from cip_ros.nodes.plant_sim import PlantSim
from cip_ros.ros.command_line import help_requested
from cip_ros.ros.spin import spin_nodes, take_flag

DRAIN_S = 0.3
"""How long the graph keeps spinning after the last sample, so the last messages reach
the recorder (s)."""


def node_class(launch: NodeLaunch) -> Callable[..., Node]:
    """The class of one described node."""
    module, name = launch.node_class.split(':')
    cls: Callable[..., Node] = getattr(importlib.import_module(module), name)
    return cls


def compose(args: GraphArguments, extra: Sequence[Callable[[], Node]] = (),
            created: list[Node] | None = None) -> list[Callable[[], Node]]:
    """Factories of the described nodes, then ``extra``, for one process.

    Each node is appended to ``created`` (when given) as it is made, in this order, so a
    caller can reach the running nodes (``created[0]`` is the stand-in for the rig).
    """
    nodes = created if created is not None else []

    def factory(launch: NodeLaunch) -> Callable[[], Node]:
        overrides = [Parameter(k, value=v) for k, v in launch.parameters.items()]

        def make() -> Node:  # the node's module is imported when it is made
            node = node_class(launch)(parameter_overrides=overrides)
            nodes.append(node)
            return node
        return make

    def keep(make: Callable[[], Node]) -> Callable[[], Node]:
        def made() -> Node:
            node = make()
            nodes.append(node)
            return node
        return made

    return [*(factory(n) for n in describe(args)), *(keep(e) for e in extra)]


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
        timer = plant.every(DRAIN_S, done)

    plant.finished.add_done_callback(start_drain)
    return drained


def take_without(argv: list[str]) -> tuple[str, ...]:
    """The nodes of ``--without a,b`` before ``--ros-args`` (removed from ``argv``)."""
    ros_start = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    if '--without' not in argv[:ros_start]:
        return ()
    at = argv.index('--without')
    if at + 1 >= ros_start:
        raise ValueError('--without needs the loop nodes to leave out, e.g. --without '
                         'controller')
    names = tuple(n for n in argv[at + 1].split(',') if n)
    del argv[at:at + 2]
    return names


def main(args: list[str] | None = None) -> int:
    """Run the composed graph (with ``--record``, and the recorder) until the scenario ends."""
    argv = list(sys.argv if args is None else args)
    if help_requested(argv, f'usage: sim_graph [-h] [--record] [--ros-args ...]\n\n{__doc__}'):
        return 0
    record = take_flag(argv, '--record')
    try:
        graph = GraphArguments(record=record, without=take_without(argv))
        factories = compose(graph)
    except ValueError as err:
        print(f'[FATAL] {err}', file=sys.stderr)
        return 1
    return spin_nodes(factories, argv, until=plant_finished, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())

