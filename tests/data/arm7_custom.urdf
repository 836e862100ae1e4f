<?xml version="1.0"?>
<!-- A 7-DoF test arm that nobody tuned the library for (tests/test_custom_robot.py): a plain URDF without a <mujoco>
     block, links listed out of order (the base link is not the first), a prismatic joint (m), a continuous joint
     without <limit> (no effort limit), a revolute joint whose <limit> gives no lower/upper (MuJoCo leaves it
     unlimited), an <inertial> without <origin> (the link frame), rotated inertial frames, an unnormalised axis, a
     mid-chain fixed link with mass and a fixed camera off the chain (so ee_link must be named). -->
<robot name="arm7_custom">
  <link name="upper"><inertial><origin xyz="0.2 0 0" rpy="0.1 0 0.2"/><mass value="3"/>
    <inertia ixx="0.004" ixy="0.0002" ixz="0" iyy="0.045" iyz="0" izz="0.045"/></inertial></link>
  <link name="base_link"><inertial><origin xyz="0 0 0.1"/><mass value="8"/>
    <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/></inertial>
    <collision><origin xyz="0 0 0.1"/><geometry><cylinder radius="0.08" length="0.2"/></geometry></collision></link>
  <link name="camera"><inertial><origin xyz="0 0 0.02"/><mass value="0.2"/>
    <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/></inertial></link>
  <link name="shoulder"><inertial><origin xyz="0 0 0.05"/><mass value="2"/>
    <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.003"/></inertial></link>
  <link name="carriage"><inertial><origin xyz="0.05 0 0" rpy="0 0.3 0"/><mass value="1"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial></link>
  <link name="fore"><inertial><origin xyz="0.15 0 0"/><mass value="1.5"/>
    <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.012" iyz="0" izz="0.012"/></inertial>
    <visual><origin xyz="0.15 0 0" rpy="0 1.5708 0"/><geometry><box size="0.05 0.05 0.3"/></geometry></visual></link>
  <link name="fore_cover"><inertial><mass value="0.3"/>
    <inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0005"/></inertial></link>
  <link name="w1"><inertial><origin xyz="0.04 0 0"/><mass value="0.8"/>
    <inertia ixx="0.0006" ixy="0" ixz="0" iyy="0.0008" iyz="0" izz="0.0008"/></inertial></link>
  <link name="w2"><inertial><origin xyz="0.03 0 0"/><mass value="0.5"/>
    <inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0004"/></inertial></link>
  <link name="w3"><inertial><origin xyz="0.02 0 0"/><mass value="0.3"/>
    <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0002"/></inertial></link>
  <link name="tcp"/>
  <joint name="yaw" type="revolute"><parent link="base_link"/><child link="shoulder"/><origin xyz="0 0 0.3"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="100" velocity="3"/><dynamics damping="0.5"/></joint>
  <joint name="pitch" type="revolute"><parent link="shoulder"/><child link="upper"/><origin xyz="0 0.05 0.1" rpy="0 -1.2 0"/>
    <axis xyz="0 2 0"/><limit lower="-2" upper="2" effort="100" velocity="3"/><dynamics damping="0.5"/></joint>
  <joint name="camera_mount" type="fixed"><parent link="upper"/><child link="camera"/><origin xyz="0.1 0 0.05"/></joint>
  <joint name="slide" type="prismatic"><parent link="upper"/><child link="carriage"/><origin xyz="0.35 -0.05 0"/>
    <axis xyz="1 0 0"/><limit lower="-0.05" upper="0.1" effort="200" velocity="0.5"/><dynamics damping="5"/></joint>
  <joint name="elbow" type="revolute"><parent link="carriage"/><child link="fore"/><origin xyz="0.05 0 0" rpy="0 1.5 0"/>
    <axis xyz="0 1 0"/><limit lower="-2.5" upper="2.5" effort="60" velocity="3"/><dynamics damping="0.3"/></joint>
  <joint name="cover_fix" type="fixed"><parent link="fore"/><child link="fore_cover"/><origin xyz="0.3 0 0" rpy="0.2 0 0"/></joint>
  <joint name="roll1" type="revolute"><parent link="fore_cover"/><child link="w1"/><origin xyz="0.02 0 0" rpy="-0.2 0 0"/>
    <axis xyz="1 0 0"/><limit effort="20" velocity="5"/><dynamics damping="0.1"/></joint>
  <joint name="wpitch" type="revolute"><parent link="w1"/><child link="w2"/><origin xyz="0.08 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="15" velocity="5"/><dynamics damping="0.05"/></joint>
  <joint name="roll2" type="continuous"><parent link="w2"/><child link="w3"/><origin xyz="0.06 0 0"/>
    <axis xyz="1 0 0"/><dynamics damping="0.02"/></joint>
  <joint name="tcp_fix" type="fixed"><parent link="w3"/><child link="tcp"/><origin xyz="0.05 0 0.02" rpy="0 0.3 0"/></joint>
</robot>
