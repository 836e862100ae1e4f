<?xml version="1.0"?>
<!-- planar3: a 3-DOF arm moving in the vertical x-z plane under gravity (-z), human upper-limb proportions
     (0.40 / 0.35 / 0.30 m links, 1.5 / 1.0 / 0.6 kg, solid-cylinder inertias about each link's COM).
     All joint axes are -y, so with q = 0 the arm points along +x and a positive angle lifts it towards +z:
     x = sum_i l_i cos(q_1 + ... + q_i), z = sum_i l_i sin(q_1 + ... + q_i).
     Link geometry is a URDF <cylinder> (URDF has no capsule; yourdfpy and pytorch-kinematics reject one).
     The <mujoco> block lets mujoco.MjModel.from_xml_path compile this file directly: the inertias written
     here are used as they are (inertiafromgeom="false"), fixed links stay bodies (fusestatic="false") so the
     end-effector body "ee_link" is addressable. MuJoCo creates no actuators from a URDF. -->
<robot name="planar3">
  <mujoco>
    <compiler angle="radian" fusestatic="false" inertiafromgeom="false" discardvisual="true" autolimits="true"/>
  </mujoco>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="2"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.05"/></geometry>
    </collision>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.6" upper="2.6" effort="40" velocity="6"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.2 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.0012" ixy="0" ixz="0" iyy="0.0206" iyz="0" izz="0.0206"/>
    </inertial>
    <visual>
      <origin xyz="0.2 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.04" length="0.4"/></geometry>
    </visual>
    <collision>
      <origin xyz="0.2 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.04" length="0.4"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.6" upper="2.6" effort="25" velocity="8"/>
    <dynamics damping="0.08" friction="0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.175 0 0" rpy="0 0 0"/>
      <mass value="1"/>
      <inertia ixx="0.0006125" ixy="0" ixz="0" iyy="0.0105146" iyz="0" izz="0.0105146"/>
    </inertial>
    <visual>
      <origin xyz="0.175 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.035" length="0.35"/></geometry>
    </visual>
    <collision>
      <origin xyz="0.175 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.035" length="0.35"/></geometry>
    </collision>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.6" upper="2.6" effort="12" velocity="10"/>
    <dynamics damping="0.05" friction="0"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="0.00027" ixy="0" ixz="0" iyy="0.004635" iyz="0" izz="0.004635"/>
    </inertial>
    <visual>
      <origin xyz="0.15 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.03" length="0.3"/></geometry>
    </visual>
    <collision>
      <origin xyz="0.15 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.03" length="0.3"/></geometry>
    </collision>
  </link>


  <!-- end-effector frame at the tip of link3 (no mass of its own) -->
  <joint name="ee_joint" type="fixed">
    <parent link="link3"/>
    <child link="ee_link"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
  </joint>
  <link name="ee_link"/>
</robot>
