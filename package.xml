<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cip_ros</name>
  <version>0.1.0</version>
  <description>
    Cart inverted pendulum driven by a stepper motor: integral LQR and integral sliding
    mode balancing controllers, state estimation, stepper pulse driver and a plant
    simulation as ROS 2 nodes, with rosbag2 recording and post-run analysis.
  </description>
  <maintainer email="cip_ros@example.org">cip_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS packages (rosdistro kilted/distribution.yaml) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- launch/*.launch.py, urdf/, rviz/ and config/diagnostic_analyzers.yaml -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>robot_state_publisher</exec_depend>
  <exec_depend>rviz2</exec_depend>
  <exec_depend>diagnostic_aggregator</exec_depend>

  <!-- Python packages (rosdistro rosdep/python.yaml; *-pip keys install with pip) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python-control-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>mcap-ros2-support</exec_depend>
  <exec_depend>python-cobs-pip</exec_depend>
  <!-- cip_ros.testing: the pytest plugin other packages' tests use (docs/testing.md) -->
  <exec_depend>python3-pytest</exec_depend>

  <!-- test/examples/test_launch_own_controller.py -->
  <test_depend>launch_testing</test_depend>
  <test_depend>python3-crcmod</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-ruff-pip</test_depend>
  <test_depend>python3-mypy</test_depend>
  <test_depend>python3-types-pyyaml</test_depend>
  <test_depend>python3-colcon-common-extensions</test_depend>
  <test_depend>ament_package</test_depend>
  <test_depend>python3-catkin-pkg-modules</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
