"""The same check as a launch_testing test, for a ROS 2 workspace (``colcon test``).

launch starts the composed simulation without the project's controller and the example
controller as a process of its own; after the graph's scenario has ended, the recorded bag
is read with cip_ros.testing.results. launch_testing comes with a ROS 2 installation and
is not on PyPI: without it this module is skipped, saying so.
"""

from __future__ import annotations

from pathlib import Path
import sys
import tempfile
import unittest

import pytest

pytest.importorskip(
    'launch_testing', reason='launch_testing comes with a ROS 2 installation (not on PyPI); '
    'run this example in a sourced ROS 2 workspace with colcon test or launch_test')

from launch.actions import ExecuteProcess  # noqa: E402
from launch_ros.actions import Node  # noqa: E402
import launch_testing.actions  # noqa: E402
import launch_testing.asserts  # noqa: E402
import launch_testing.markers  # noqa: E402

from cip_ros.testing.results import RunResult  # noqa: E402
from launch import LaunchDescription  # noqa: E402

HERE = Path(__file__).resolve().parent
BAG = Path(tempfile.mkdtemp(prefix='cip_ros_launch_example_')) / 'bag'


@pytest.mark.launch_test
@launch_testing.markers.keep_alive
def generate_test_description() -> tuple[LaunchDescription, dict[str, object]]:
    """plant_sim, the loop nodes but the controller, the recorder; and our controller."""
    graph = Node(package='cip_ros', executable='sim_graph', output='screen',
                 arguments=['--record', '--without', 'controller'],
                 parameters=[{'sim.duration_s': 10.0, 'recorder.bag_path': str(BAG)}])
    controller = ExecuteProcess(cmd=[sys.executable, str(HERE / 'balance_controller.py')],
                                output='screen')
    return (LaunchDescription([graph, controller, launch_testing.actions.ReadyToTest()]),
            {'graph': graph})


class TestTheRun(unittest.TestCase):
    """While the processes run."""

    def test_the_scenario_runs_to_its_end(self, proc_info, graph) -> None:  # noqa: ANN001
        proc_info.assertWaitForShutdown(process=graph, timeout=180)


@launch_testing.post_shutdown_test()
class TestTheBag(unittest.TestCase):
    """After the processes have stopped."""

    def test_the_pendulum_stayed_up(self, proc_info, graph) -> None:  # noqa: ANN001
        launch_testing.asserts.assertExitCodes(proc_info, process=graph)
        result = RunResult.read(BAG, 0, '')
        result.assert_balanced()
        result.assert_below('iae_x', 1.0)
