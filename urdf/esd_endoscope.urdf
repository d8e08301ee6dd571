<?xml version="1.0"?>
<!--
  3-DoF endoscopic robot of the esd_ros package, q = (d1, theta2, theta3).

  Must stay identical to esd_ros/model/robot.py (RobotParameters()): l1 = 0.003,
  l2 = 0.01, lend = 0.017 m. Every link is a stainless-steel tube (outer diameter 0.0037 m,
  working channel 0.0028 m, 7850 kg/m^3) starting at its joint frame and running along +z;
  inertias are about the COM, axes parallel to the link frame.
  test/test_robot.py checks every number below against the Python parameters and compares
  Pinocchio's kinematics/dynamics of this file against the closed forms.

  Tip: x = lend sin(theta3), y = -r sin(theta2), z = d1 + l1 + r cos(theta2),
  r = l2 + lend cos(theta3); tip orientation Rx(theta2) Ry(theta3).
-->
<robot name="esd_endoscope">
  <material name="stainless_steel">
    <color rgba="0.75 0.75 0.78 1.0"/>
  </material>

  <link name="base_link"/>

  <!-- Insertion: link1's origin is at z = d1 along the base z axis. -->
  <joint name="d1" type="prismatic">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.02" upper="0.06" velocity="0.05" effort="1.0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.0 0.0 0.0015" rpy="0 0 0"/>
      <mass value="0.00010820234147585798"/>
      <inertia ixx="2.267515318553449e-10" ixy="0.0" ixz="0.0" iyy="2.267515318553449e-10" iyz="0.0" izz="2.911995514969028e-10"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0015" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.00185" length="0.003"/>
      </geometry>
      <material name="stainless_steel"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0015" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.00185" length="0.003"/>
      </geometry>
    </collision>
  </link>

  <!-- Bending joint 2 about x, l1 above link1's origin. -->
  <joint name="theta2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.003" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1.4" upper="1.4" velocity="2.0" effort="0.1"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.0 0.0 0.005" rpy="0 0 0"/>
      <mass value="0.0003606744715861933"/>
      <inertia ixx="3.4909531823797824e-09" ixy="0.0" ixz="0.0" iyy="3.4909531823797824e-09" iyz="0.0" izz="9.706651716563426e-10"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.005" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.00185" length="0.01"/>
      </geometry>
      <material name="stainless_steel"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.005" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.00185" length="0.01"/>
      </geometry>
    </collision>
  </link>

  <!-- Bending joint 3 about link2's y, l2 along link2's z. -->
  <joint name="theta3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0.01" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.4" upper="1.4" velocity="2.0" effort="0.1"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0.0 0.0 0.0085" rpy="0 0 0"/>
      <mass value="0.0006131466016965286"/>
      <inertia ixx="1.5591679386765956e-08" ixy="0.0" ixz="0.0" iyy="1.5591679386765956e-08" iyz="0.0" izz="1.6501307918157826e-09"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0085" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.00185" length="0.017"/>
      </geometry>
      <material name="stainless_steel"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0085" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.00185" length="0.017"/>
      </geometry>
    </collision>
  </link>

  <!-- Instrument tip, lend along link3's z. -->
  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip_link"/>
    <origin xyz="0 0 0.017" rpy="0 0 0"/>
  </joint>

  <link name="tip_link"/>
</robot>
