r"""rig_graph: rig_bridge and the four loop nodes in one process on one EventsExecutor.

The rig's counterpart of sim_graph, from the same graph description
(``GraphArguments(sim=False)``: rig_bridge in place of plant_sim, every node in real
time) and the same parameters (``--params-file``, ``-p``). At start it configures the
bridge, then activates it once the graph is connected (the encoder driver, and with
``--record`` the recorder, subscribe to ``encoder/counts``; the stepper driver publishes
``stepper/command``), as plant_sim waits for its subscribers before its first sample;
the process exits with code 2, the reason printed, when either transition is refused or
the graph does not connect within ``CONNECT_S``. The controller arms on the first safe
state estimate (``safety.arm_on_start``). SIGINT or SIGTERM deactivates the bridge
(DISARM, outputs off) before the process ends; so does a device error, after the
bridge's error path, with exit code 2. A device reset is not an error: the bridge
deactivates, runs the handshake again and stays inactive, and the process runs on until
the operator activates the bridge again (``ros2 lifecycle set /cip/rig_bridge activate``)
and arms the controller (docs/rig.md).

    virtual_rig --hold                       # prints /dev/pts/N (or a rig's /dev/ttyACM0)
    rig_graph [--record] --ros-args --params-file config/cip_ros.yaml \
        -p rig.port:=/dev/pts/N -p recorder.bag_path:=run1

``--record`` adds the recorder node to the process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import sys
import time

from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.node import Node
from rclpy.task import Future

from cip_ros.graph.description import GraphArguments
from cip_ros.graph.topics import STEPPER_COMMAND
from cip_ros.nodes.rig_bridge import RigBridge
from cip_ros.nodes.sim_graph import compose, DRAIN_S
from cip_ros.ros.command_line import help_requested
from cip_ros.ros.spin import spin_nodes, take_flag

CONNECT_S = 60.0
"""How long the bridge waits for the graph to connect before it gives up (s)."""
CONNECT_PERIOD_S = 0.01


def bring_up(record: bool) -> Callable[[Sequence[Node]], Future[bool]]:
    """The ``until`` of spin_nodes: configure, activate once connected, end after an error.

    The future completes with False when configure or activate is refused, when the
    graph does not connect in time, or ``DRAIN_S`` after the bridge's error path.
    """
    def until(nodes: Sequence[Node]) -> Future[bool]:
        bridge = nodes[0]
        assert isinstance(bridge, RigBridge)
        done: Future[bool] = Future()
        if not _transition(bridge, 'configure', bridge.trigger_configure, done):
            return done
        wanted = 2 if record else 1
        deadline = time.monotonic() + CONNECT_S
        stepper = bridge.resolve_topic_name(STEPPER_COMMAND.name)

        def connect() -> None:
            connected = bridge.counts_pub.get_subscription_count() >= wanted and \
                bridge.count_publishers(stepper) >= 1
            if not connected and time.monotonic() < deadline:
                return
            timer.cancel()
            if not connected:
                print(f'[FATAL] rig_graph: the graph did not connect within {CONNECT_S:g} s',
                      file=sys.stderr)
                done.set_result(False)
            else:
                _transition(bridge, 'activate', bridge.trigger_activate, done)
        timer = bridge.every(CONNECT_PERIOD_S, connect)

        def start_drain(finished: Future[bool]) -> None:
            def drained() -> None:
                drain.cancel()
                if not done.done():
                    done.set_result(bool(finished.result()))
            drain = bridge.every(DRAIN_S, drained)

        bridge.finished.add_done_callback(start_drain)
        return done
    return until


def _transition(bridge: RigBridge, step: str, transition: Callable[[], object],
                done: Future[bool]) -> bool:
    if transition() == TransitionCallbackReturn.SUCCESS:
        return True
    print(f'[FATAL] rig_graph: {step} of {bridge.get_fully_qualified_name()} failed: '
          f'{bridge.device_error or "see the log"}', file=sys.stderr)
    done.set_result(False)
    return False


def main(args: list[str] | None = None) -> int:
    """Run the composed rig graph (with ``--record``, and the recorder) until stopped."""
    argv = list(sys.argv if args is None else args)
    if help_requested(argv, f'usage: rig_graph [-h] [--record] [--ros-args ...]\n\n{__doc__}'):
        return 0
    record = take_flag(argv, '--record')
    return spin_nodes(compose(GraphArguments(sim=False, record=record)), argv,
                      until=bring_up(record), fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
