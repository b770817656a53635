"""The cip_ros graph on a rig: rig_bridge on the device's serial port, in real time.

    ros2 launch cip_ros rig.launch.py params_file:=/path/to/rig.yaml
    ros2 launch cip_ros rig.launch.py port:=/dev/ttyACM0 record:=true rviz:=true

The nodes of cip_ros.launch.py with rig_bridge standing in for plant_sim, in real time
whatever the file says; the bridge, a lifecycle node, is configured (the device identified
and configured) and then activated (armed) as soon as it starts. docs/rig.md is the
bring-up.
"""

from cip_ros.ros.launching import launch_description


def generate_launch_description():
    """The rig graph."""
    return launch_description(rig=True)
