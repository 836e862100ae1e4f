<?xml version="1.0"?>
<!-- arm7: a 7-DOF anthropomorphic arm with the kinematic structure and proportions of a lightweight robot arm
     (KUKA LWR-like): shoulder yaw / pitch / roll, elbow pitch, wrist roll / pitch / roll. Upper arm 0.40 m,
     forearm 0.39 m, hand 0.078 m plus a 0.05 m flange; 16.6 kg of moving links with solid-cylinder inertias
     and small products of inertia and COM offsets. Mounted upright on a fixed 0.8 m pedestal ("base_link",
     fixed to the world at the origin) so that the shoulder is at z = 1.0 m and the arm can swing a tool
     horizontally in front of it (+x). At q = 0 the arm points straight up (+z).
     "ee_link" is the tool flange (fixed to link7, z along the forearm axis): a tool such as the T-ball bat
     mounts there. Link geometry is a URDF <cylinder> (URDF has no capsule).
     The <mujoco> block lets mujoco.MjModel.from_xml_path compile this file directly (see planar3.urdf). -->
<robot name="arm7">
  <mujoco>
    <compiler angle="radian" fusestatic="false" inertiafromgeom="false" discardvisual="true" autolimits="true"/>
  </mujoco>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.4" rpy="0 0 0"/>
      <mass value="20"/>
      <inertia ixx="1.1167" ixy="0" ixz="0" iyy="1.1167" iyz="0" izz="0.1"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.4" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1" length="0.8"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.4" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1" length="0.8"/></geometry>
    </collision>
  </link>

  <joint name="shoulder_yaw" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.8" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="2.967" effort="176" velocity="1.92"/>
    <dynamics damping="0.5" friction="0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0 0.01 0.1" rpy="0 0 0"/>
      <mass value="4"/>
      <inertia ixx="0.0169333" ixy="0" ixz="0" iyy="0.0169333" iyz="0.002" izz="0.0072"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.2"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.2"/></geometry>
    </collision>
  </link>

  <joint name="shoulder_pitch" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094" upper="2.094" effort="176" velocity="1.92"/>
    <dynamics damping="0.5" friction="0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0 -0.01 0.1" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.0148167" ixy="0" ixz="0" iyy="0.0148167" iyz="-0.002" izz="0.0063"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.2"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.2"/></geometry>
    </collision>
  </link>

  <joint name="upper_arm_roll" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="2.967" effort="100" velocity="2.23"/>
    <dynamics damping="0.3" friction="0"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0 0.01 0.1" rpy="0 0 0"/>
      <mass value="3"/>
      <inertia ixx="0.0122688" ixy="0" ixz="0" iyy="0.0122688" iyz="0.0015" izz="0.0045375"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.2"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.2"/></geometry>
    </collision>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094" upper="2.094" effort="100" velocity="2.23"/>
    <dynamics damping="0.3" friction="0"/>
  </joint>

  <link name="link4">
    <inertial>
      <origin xyz="0 -0.008 0.1" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.00989583" ixy="0" ixz="0" iyy="0.00989583" iyz="-0.001" izz="0.003125"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.2"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.2"/></geometry>
    </collision>
  </link>

  <joint name="forearm_roll" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="2.967" effort="100" velocity="3.56"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>

  <link name="link5">
    <inertial>
      <origin xyz="0 0.006 0.095" rpy="0 0 0"/>
      <mass value="2"/>
      <inertia ixx="0.00702917" ixy="0" ixz="0" iyy="0.00702917" iyz="0.0008" izz="0.002025"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.095" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.19"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.095" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.19"/></geometry>
    </collision>
  </link>

  <joint name="wrist_pitch" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0.19" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094" upper="2.094" effort="30" velocity="3.21"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>

  <link name="link6">
    <inertial>
      <origin xyz="0 0.004 0.039" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.0010884" ixy="0" ixz="0" iyy="0.0010884" iyz="0" izz="0.00096"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.039" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.078"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.039" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.078"/></geometry>
    </collision>
  </link>

  <joint name="wrist_roll" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0 0 0.078" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="2.967" effort="30" velocity="3.21"/>
    <dynamics damping="0.05" friction="0"/>
  </joint>

  <link name="link7">
    <inertial>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.000205833" ixy="0" ixz="0" iyy="0.000205833" iyz="0" izz="0.000245"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.035" length="0.05"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.035" length="0.05"/></geometry>
    </collision>
  </link>


  <!-- tool flange: where a tool (the T-ball bat) mounts; no mass of its own -->
  <joint name="ee_joint" type="fixed">
    <parent link="link7"/>
    <child link="ee_link"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
  </joint>
  <link name="ee_link"/>
</robot>
