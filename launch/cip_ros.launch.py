"""The cip_ros graph, one process per node, as cip_ros.graph.description describes it.

    ros2 launch cip_ros cip_ros.launch.py
    ros2 launch cip_ros cip_ros.launch.py controller_type:=ilqr scenario:=disturbance record:=true
    ros2 launch cip_ros cip_ros.launch.py mode:=realtime params_file:=/path/to/my.yaml rviz:=true

The parameters file comes first; ``mode``, ``controller_type``, ``alpha`` and ``scenario``
override it only when they are given. The launch ends when plant_sim's scenario is over.
For a rig, rig.launch.py. ``ros2 launch cip_ros cip_ros.launch.py --show-args`` lists
every argument.
"""

from cip_ros.ros.launching import launch_description


def generate_launch_description():
    """The simulated graph."""
    return launch_description(rig=False)
