<?xml version="1.0"?>
<!--
  Franka Emika Panda (7 axes) with the Franka Hand — multiflex robot description.

  Written for multiflex from Franka's published parameters (no meshes, no inertials; not derived
  from franka_description or example-robot-data):
    Franka Control Interface (FCI) documentation, "Robot and interface specifications",
    https://frankaemika.github.io/docs/control_parameters.html
      - kinematics: the modified (Craig) Denavit-Hartenberg table, joints 1..7 and the flange:
          joint   a [m]     d [m]    alpha [rad]   theta
            1     0         0.333     0            q1
            2     0         0         -pi/2        q2
            3     0         0.316     pi/2         q3
            4     0.0825    0         pi/2         q4
            5    -0.0825    0.384     -pi/2        q5
            6     0         0         pi/2         q6
            7     0.088     0         pi/2         q7
          flange  0         0.107     0            0
      - joint limits q_min/q_max [rad], qdot_max [rad/s] (the Panda's, not the FR3's).
    The Franka Hand: flange to hand rotated -pi/4 about z; TCP 0.1034 m along the hand's z
    (the documented default end-effector frame); fingers 0.0584 m from the hand origin.

  Frames: panda_linkN is the modified-DH frame N, so a URDF joint origin is
  X_N = TransX(a) RotX(alpha) TransZ(d), i.e. xyz = (a, -d sin(alpha), d cos(alpha)),
  rpy = (alpha, 0, 0), and the joint turns about z. q = 0 is the DH zero (no offsets).
  panda_link8 is the flange (0.107 m along link-7 z). Limits here in rad, rad/s; panda.toml
  carries the same numbers in degrees and the loader checks that both agree. Efforts are the
  published nominal torques [Nm] (not used by multiflex).

  Gripper: the model keeps the fingers at a fixed opening (30 mm each side).
-->
<robot name="panda">
  <link name="panda_link0"/>
  <link name="panda_link1"/>
  <link name="panda_link2"/>
  <link name="panda_link3"/>
  <link name="panda_link4"/>
  <link name="panda_link5"/>
  <link name="panda_link6"/>
  <link name="panda_link7"/>
  <link name="panda_link8"/>
  <link name="panda_hand"/>
  <link name="panda_leftfinger"/>
  <link name="panda_rightfinger"/>
  <link name="panda_hand_tcp"/>

  <joint name="panda_joint1" type="revolute">
    <parent link="panda_link0"/>
    <child link="panda_link1"/>
    <!-- modified DH: a = 0.0 m, d = 0.333 m, alpha = +0 pi/2 -->
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.175" effort="87"/>
  </joint>
  <joint name="panda_joint2" type="revolute">
    <parent link="panda_link1"/>
    <child link="panda_link2"/>
    <!-- modified DH: a = 0.0 m, d = 0.0 m, alpha = -1 pi/2 -->
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" velocity="2.175" effort="87"/>
  </joint>
  <joint name="panda_joint3" type="revolute">
    <parent link="panda_link2"/>
    <child link="panda_link3"/>
    <!-- modified DH: a = 0.0 m, d = 0.316 m, alpha = +1 pi/2 -->
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.175" effort="87"/>
  </joint>
  <joint name="panda_joint4" type="revolute">
    <parent link="panda_link3"/>
    <child link="panda_link4"/>
    <!-- modified DH: a = 0.0825 m, d = 0.0 m, alpha = +1 pi/2 -->
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" velocity="2.175" effort="87"/>
  </joint>
  <joint name="panda_joint5" type="revolute">
    <parent link="panda_link4"/>
    <child link="panda_link5"/>
    <!-- modified DH: a = -0.0825 m, d = 0.384 m, alpha = -1 pi/2 -->
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.61" effort="12"/>
  </joint>
  <joint name="panda_joint6" type="revolute">
    <parent link="panda_link5"/>
    <child link="panda_link6"/>
    <!-- modified DH: a = 0.0 m, d = 0.0 m, alpha = +1 pi/2 -->
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" velocity="2.61" effort="12"/>
  </joint>
  <joint name="panda_joint7" type="revolute">
    <parent link="panda_link6"/>
    <child link="panda_link7"/>
    <!-- modified DH: a = 0.088 m, d = 0.0 m, alpha = +1 pi/2 -->
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.61" effort="12"/>
  </joint>

  <joint name="panda_joint8" type="fixed">
    <!-- the flange: modified DH a = 0, d = 0.107, alpha = 0 -->
    <parent link="panda_link7"/>
    <child link="panda_link8"/>
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>

  <joint name="panda_hand_joint" type="fixed">
    <parent link="panda_link8"/>
    <child link="panda_hand"/>
    <origin xyz="0 0 0" rpy="0 0 -0.7853981633974483"/>
  </joint>

  <joint name="panda_finger_joint1" type="fixed">
    <!-- fixed opening: 30 mm (the real finger is prismatic along y, 0..40 mm) -->
    <parent link="panda_hand"/>
    <child link="panda_leftfinger"/>
    <origin xyz="0 0.03 0.0584" rpy="0 0 0"/>
  </joint>

  <joint name="panda_finger_joint2" type="fixed">
    <parent link="panda_hand"/>
    <child link="panda_rightfinger"/>
    <origin xyz="0 -0.03 0.0584" rpy="0 0 0"/>
  </joint>

  <joint name="panda_hand_tcp_joint" type="fixed">
    <parent link="panda_hand"/>
    <child link="panda_hand_tcp"/>
    <origin xyz="0 0 0.1034" rpy="0 0 0"/>
  </joint>
</robot>
