<?xml version="1.0"?>
<!--
  Cart inverted pendulum of cip_ros, for robot_state_publisher and RViz.

  Joints carry the names and units of /cip/joint_states (sensor_msgs/JointState):
    cart      prismatic along the rail (x), m, 0 = the cart's home in the middle of the rail;
    pendulum  revolute about +y, rad, 0 = upright; a positive angle tilts the tip towards +x.

  Dimensions are the model's (cip_ros/core/config.py): pendulum mass 0.188 kg, pivot to
  centre of mass L = 0.34 m (rod length 2L = 0.68 m), inertia about the centre of mass
  I = m_p L^2 / 3 = m_p (2L)^2 / 12 (uniform thin rod); cart mass 0.8 kg. The rail's end
  stops at +-0.5 m are the configuration's assumed ones (safety.end_stop_m). Cart and rail
  sizes are drawing sizes, not measurements.

  The rail is the root link and carries no inertial element: KDL, under robot_state_publisher,
  warns about an inertia on the root link and ignores it.
-->
<robot name="cip_ros">
  <material name="rail_grey">
    <color rgba="0.6 0.6 0.6 1.0"/>
  </material>
  <material name="cart_blue">
    <color rgba="0.2 0.4 0.8 1.0"/>
  </material>
  <material name="pendulum_orange">
    <color rgba="0.9 0.5 0.1 1.0"/>
  </material>

  <link name="rail">
    <visual>
      <geometry>
        <box size="1.0 0.02 0.02"/>
      </geometry>
      <material name="rail_grey"/>
    </visual>
  </link>

  <!-- Box 0.10 x 0.08 x 0.05 m: I = m (b^2 + c^2) / 12 about each axis. -->
  <link name="cart">
    <visual>
      <geometry>
        <box size="0.10 0.08 0.05"/>
      </geometry>
      <material name="cart_blue"/>
    </visual>
    <collision>
      <geometry>
        <box size="0.10 0.08 0.05"/>
      </geometry>
    </collision>
    <inertial>
      <mass value="0.8"/>
      <inertia ixx="5.93333e-4" ixy="0.0" ixz="0.0" iyy="8.33333e-4" iyz="0.0"
               izz="1.09333e-3"/>
    </inertial>
  </link>

  <!-- Rod of radius 6 mm from the pivot (link origin) along +z; centre of mass at L. -->
  <link name="pendulum">
    <visual>
      <origin xyz="0 0 0.34" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.006" length="0.68"/>
      </geometry>
      <material name="pendulum_orange"/>
    </visual>
    <inertial>
      <origin xyz="0 0 0.34" rpy="0 0 0"/>
      <mass value="0.188"/>
      <inertia ixx="7.24427e-3" ixy="0.0" ixz="0.0" iyy="7.24427e-3" iyz="0.0"
               izz="3.384e-6"/>
    </inertial>
  </link>

  <!-- The cart's centre rides 0.035 m above the rail's axis; effort = 0.8 kg x 20 m/s^2 and
       velocity 1 m/s are the stepper limits of the default configuration. -->
  <joint name="cart" type="prismatic">
    <parent link="rail"/>
    <child link="cart"/>
    <origin xyz="0 0 0.035" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" effort="16.0" velocity="1.0"/>
  </joint>

  <!-- Pivot on the cart's front face (-y). Unactuated: no effort; URDF requires a velocity
       bound, which only tools read. -->
  <joint name="pendulum" type="revolute">
    <parent link="cart"/>
    <child link="pendulum"/>
    <origin xyz="0 -0.05 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="0.0" velocity="50.0"/>
  </joint>
</robot>
