<?xml version="1.0"?>
<!-- The AgileX PiPER arm for bas: written by this project from the numbers in its PiPER notes
     (joint origins, axes, limits, link masses); collision and visual shapes are simple boxes. -->
<robot name="piper">
  <link name="base_link">
    <inertial><origin xyz="0 0 0.06" rpy="0 0 0"/><mass value="1.02"/><inertia ixx="1.020e-04" ixy="0" ixz="0" iyy="1.020e-04" iyz="0" izz="1.020e-04"/></inertial>
    <visual><origin xyz="0 0 0.06" rpy="0 0 0"/><geometry><box size="0.06 0.06 0.12"/></geometry></visual>
    <collision><origin xyz="0 0 0.06" rpy="0 0 0"/><geometry><box size="0.06 0.06 0.12"/></geometry></collision>
  </link>
  <link name="link1">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.71"/><inertia ixx="7.100e-05" ixy="0" ixz="0" iyy="7.100e-05" iyz="0" izz="7.100e-05"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><box size="0.05 0.05 0.06"/></geometry></visual>
    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry><box size="0.05 0.05 0.06"/></geometry></collision>
  </link>
  <link name="link2">
    <inertial><origin xyz="0.14 0 0" rpy="0 0 0"/><mass value="1.16"/><inertia ixx="1.160e-04" ixy="0" ixz="0" iyy="1.160e-04" iyz="0" izz="1.160e-04"/></inertial>
    <visual><origin xyz="0.14 0 0" rpy="0 0 0"/><geometry><box size="0.30 0.05 0.05"/></geometry></visual>
    <collision><origin xyz="0.14 0 0" rpy="0 0 0"/><geometry><box size="0.30 0.05 0.05"/></geometry></collision>
  </link>
  <link name="link3">
    <inertial><origin xyz="0 -0.12 0" rpy="0 0 0"/><mass value="0.5"/><inertia ixx="5.000e-05" ixy="0" ixz="0" iyy="5.000e-05" iyz="0" izz="5.000e-05"/></inertial>
    <visual><origin xyz="0 -0.12 0" rpy="0 0 0"/><geometry><box size="0.05 0.25 0.05"/></geometry></visual>
    <collision><origin xyz="0 -0.12 0" rpy="0 0 0"/><geometry><box size="0.05 0.25 0.05"/></geometry></collision>
  </link>
  <link name="link4">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.38"/><inertia ixx="3.800e-05" ixy="0" ixz="0" iyy="3.800e-05" iyz="0" izz="3.800e-05"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><box size="0.04 0.04 0.06"/></geometry></visual>
    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry><box size="0.04 0.04 0.06"/></geometry></collision>
  </link>
  <link name="link5">
    <inertial><origin xyz="0 -0.04 0" rpy="0 0 0"/><mass value="0.383"/><inertia ixx="3.830e-05" ixy="0" ixz="0" iyy="3.830e-05" iyz="0" izz="3.830e-05"/></inertial>
    <visual><origin xyz="0 -0.04 0" rpy="0 0 0"/><geometry><box size="0.04 0.04 0.06"/></geometry></visual>
    <collision><origin xyz="0 -0.04 0" rpy="0 0 0"/><geometry><box size="0.04 0.04 0.06"/></geometry></collision>
  </link>
  <link name="link6">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.007"/><inertia ixx="1.000e-06" ixy="0" ixz="0" iyy="1.000e-06" iyz="0" izz="1.000e-06"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><box size="0.03 0.03 0.01"/></geometry></visual>
    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry><box size="0.03 0.03 0.01"/></geometry></collision>
  </link>
  <link name="gripper_base">
    <inertial><origin xyz="0 0 0.07" rpy="0 0 0"/><mass value="0.45"/><inertia ixx="4.500e-05" ixy="0" ixz="0" iyy="4.500e-05" iyz="0" izz="4.500e-05"/></inertial>
    <visual><origin xyz="0 0 0.07" rpy="0 0 0"/><geometry><box size="0.08 0.04 0.04"/></geometry></visual>
    <collision><origin xyz="0 0 0.07" rpy="0 0 0"/><geometry><box size="0.08 0.04 0.04"/></geometry></collision>
  </link>
  <link name="link7">
    <inertial><origin xyz="0 0 0.01" rpy="0 0 0"/><mass value="0.025"/><inertia ixx="2.500e-06" ixy="0" ixz="0" iyy="2.500e-06" iyz="0" izz="2.500e-06"/></inertial>
    <visual><origin xyz="0 0 0.01" rpy="0 0 0"/><geometry><box size="0.02 0.02 0.02"/></geometry></visual>
    <collision><origin xyz="0 0 0.01" rpy="0 0 0"/><geometry><box size="0.02 0.02 0.02"/></geometry></collision>
  </link>
  <link name="link8">
    <inertial><origin xyz="0 0 0.01" rpy="0 0 0"/><mass value="0.025"/><inertia ixx="2.500e-06" ixy="0" ixz="0" iyy="2.500e-06" iyz="0" izz="2.500e-06"/></inertial>
    <visual><origin xyz="0 0 0.01" rpy="0 0 0"/><geometry><box size="0.02 0.02 0.02"/></geometry></visual>
    <collision><origin xyz="0 0 0.01" rpy="0 0 0"/><geometry><box size="0.02 0.02 0.02"/></geometry></collision>
  </link>
  <joint name="joint1" type="revolute"><parent link="base_link"/><child link="link1"/><origin xyz="0 0 0.123" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-2.618" upper="2.618" effort="100" velocity="5"/></joint>
  <joint name="joint2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="0 0 0" rpy="1.5708 -0.1359 -3.1416"/><axis xyz="0 0 1"/><limit lower="0" upper="3.14" effort="100" velocity="5"/></joint>
  <joint name="joint3" type="revolute"><parent link="link2"/><child link="link3"/><origin xyz="0.28503 0 0" rpy="0 0 -1.7939"/><axis xyz="0 0 1"/><limit lower="-2.967" upper="0" effort="100" velocity="5"/></joint>
  <joint name="joint4" type="revolute"><parent link="link3"/><child link="link4"/><origin xyz="-0.021984 -0.25075 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-1.745" upper="1.745" effort="100" velocity="5"/></joint>
  <joint name="joint5" type="revolute"><parent link="link4"/><child link="link5"/><origin xyz="0 0 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-1.22" upper="1.22" effort="100" velocity="5"/></joint>
  <joint name="joint6" type="revolute"><parent link="link5"/><child link="link6"/><origin xyz="8.8259e-05 -0.091 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-2.094" upper="2.094" effort="100" velocity="3"/></joint>
  <joint name="joint6_to_gripper_base" type="fixed"><parent link="link6"/><child link="gripper_base"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <joint name="joint7" type="prismatic"><parent link="gripper_base"/><child link="link7"/><origin xyz="0 0 0.1358" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="0" upper="0.035" effort="10" velocity="1"/></joint>
  <joint name="joint8" type="prismatic"><parent link="gripper_base"/><child link="link8"/><origin xyz="0 0 0.1358" rpy="1.5708 0 -3.1416"/><axis xyz="0 0 -1"/><limit lower="-0.035" upper="0" effort="10" velocity="1"/></joint>
</robot>
