<?xml version="1.0"?>
<!--
  OMRON (Adept) Viper 650 with a two-finger parallel gripper — multiflex robot description.

  Written for multiflex from the figures in shared/reference/viper650.md (standard DH table,
  joint ranges and speeds); kinematics only (no inertials, no meshes). Collision capsules,
  acceleration limits and the held-part slot live in viper650.toml next to this file.

  Frames: every link frame is parallel to base_link at q = 0 (ROS-Industrial style), origins on
  the joint axes. base_link: origin on the mounting surface (table top), z up, x forward.
  Joint zero = standard-DH zero with the theta offsets of viper650.md, i.e. the DH angles are
      theta_i = q_i + offset_i,   offset = (0, 0, -pi, 0, 0, 0)
  and the DH flange frame 6 equals link6 rotated by pi about z:  T6_DH(q) = T_link6(q) * Rz(pi).
  At q = 0 the upper arm points forward (+x), the forearm and the flange point up (+z).
  The joint axes below are the DH z_{i-1} axes at q = 0, so positive directions agree with DH.

  Limits: URDF radians / rad/s (viper650.md gives degrees; viper650.toml carries the same
  numbers in degrees and the loader checks that both agree). Efforts are nominal placeholders.

  Gripper: body on the flange, two fingers at a fixed opening along y (the model does not move
  the fingers), TCP ("tcp") between the fingertips, z along the approach direction.
-->
<robot name="viper650">
  <link name="base_link"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="link3"/>
  <link name="link4"/>
  <link name="link5"/>
  <link name="link6"/>
  <link name="gripper"/>
  <link name="finger_left"/>
  <link name="finger_right"/>
  <link name="tcp"/>

  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.203" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- -170 .. +170 deg, 328 deg/s -->
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" velocity="5.724679946541401" effort="150"/>
  </joint>

  <joint name="joint_2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.075 0 0.132" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <!-- -190 .. +45 deg, 300 deg/s -->
    <limit lower="-3.3161255787892263" upper="0.7853981633974483" velocity="5.235987755982989" effort="150"/>
  </joint>

  <joint name="joint_3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.270 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <!-- -29 .. +256 deg, 375 deg/s -->
    <limit lower="-0.5061454830783556" upper="4.468042885105484" velocity="6.544984694978735" effort="80"/>
  </joint>

  <joint name="joint_4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="-0.090 0 0.108" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- -190 .. +190 deg, 375 deg/s -->
    <limit lower="-3.3161255787892263" upper="3.3161255787892263" velocity="6.544984694978735" effort="20"/>
  </joint>

  <joint name="joint_5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.187" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <!-- -120 .. +120 deg, 375 deg/s -->
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" velocity="6.544984694978735" effort="20"/>
  </joint>

  <joint name="joint_6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0.080" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- -360 .. +360 deg, 600 deg/s -->
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="10.471975511965978" effort="10"/>
  </joint>

  <!-- two-finger gripper (fixed opening) -->
  <joint name="flange_gripper" type="fixed">
    <parent link="link6"/>
    <child link="gripper"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <joint name="gripper_finger_left" type="fixed">
    <parent link="gripper"/>
    <child link="finger_left"/>
    <origin xyz="0 0.052 0.090" rpy="0 0 0"/>
  </joint>

  <joint name="gripper_finger_right" type="fixed">
    <parent link="gripper"/>
    <child link="finger_right"/>
    <origin xyz="0 -0.052 0.090" rpy="0 0 0"/>
  </joint>

  <!-- tool centre point between the fingertips; z = approach direction, y = finger opening -->
  <joint name="gripper_tcp" type="fixed">
    <parent link="gripper"/>
    <child link="tcp"/>
    <origin xyz="0 0 0.120" rpy="0 0 0"/>
  </joint>
</robot>
