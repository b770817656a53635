"""Start the cip_ros loop as five processes (ROS 2 installations with launch_ros).

    ros2 launch cip_ros cip_ros.launch.py mode:=lockstep controller_type:=smc alpha:=0.7
    ros2 launch cip_ros cip_ros.launch.py mode:=realtime params_file:=/path/to/rig.yaml

On a rig, leave out plant_sim (``sim:=false``) and let the hardware's encoder and
stepper bridges take its topics.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

from launch import LaunchDescription

LOOP_EXECUTABLES = ('encoder_driver', 'state_estimator', 'controller', 'stepper_driver')


def generate_launch_description():
    """Launch plant_sim (optional) and the four loop nodes in namespace /cip."""
    default_params = os.path.join(get_package_share_directory('cip_ros'), 'config',
                                  'cip_ros.yaml')
    params = LaunchConfiguration('params_file')
    mode = LaunchConfiguration('mode')
    sim_time = PythonExpression(["'", mode, "' == 'lockstep'"])
    overrides = {
        'controller_type': LaunchConfiguration('controller_type'),
        'alpha': LaunchConfiguration('alpha'),
    }
    nodes = [
        Node(package='cip_ros', executable='plant_sim', namespace='cip', output='screen',
             parameters=[params, {'mode': mode, 'scenario': LaunchConfiguration('scenario')}],
             condition=IfCondition(LaunchConfiguration('sim'))),
    ]
    for executable in LOOP_EXECUTABLES:
        nodes.append(Node(package='cip_ros', executable=executable, namespace='cip',
                          output='screen',
                          parameters=[params, overrides, {'use_sim_time': sim_time}]))
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params),
        DeclareLaunchArgument('mode', default_value='lockstep',
                              description='lockstep | realtime'),
        DeclareLaunchArgument('scenario', default_value='stabilization'),
        DeclareLaunchArgument('controller_type', default_value='smc'),
        DeclareLaunchArgument('alpha', default_value='0.7'),
        DeclareLaunchArgument('sim', default_value='true'),
        *nodes,
    ])
