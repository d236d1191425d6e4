<?xml version="1.0"?>
<robot name="miro_flexbase_3d">
  <!--
  miro_flexbase_3d: the URDF twin of miro_flexbase_3d.xml, written from it by flexbase_control.core.mjcf_urdf
  (python -m, with its write option): edit the MJCF file, then rewrite this one.
  Not in URDF, so given to the controller and the estimator as parameters:
    robot.rotor_inertia_kgm2: [0.05, 0.05, 0.03, 0.03, 0.02, 0.01, 0.01]   # the MJCF's armature, kg m^2
    robot.ee_frame: ee, robot.elbow_joint: joint3   # the MJCF's metadata (these are the defaults for a URDF)
  Gravity 0 0 -9.81 m/s^2 (pinocchio's default, as the MJCF's).  Velocity limits: KUKA LBR iiwa 14
  data sheet; the base's <limit> is a placeholder (passive and unlimited in the MJCF).  No geometry:
  the MJCF's geoms are visual only.
  -->
  <link name="world" />
  <joint name="base_x" type="prismatic">
    <parent link="world" />
    <child link="base_x_link" />
    <origin xyz="0 0 0.6" rpy="0 0 0" />
    <axis xyz="1 0 0" />
    <limit lower="-1" upper="1" effort="0" velocity="0" />
  </joint>
  <link name="base_x_link" />
  <joint name="base_y" type="prismatic">
    <parent link="base_x_link" />
    <child link="base_y_link" />
    <origin xyz="0 0 0" rpy="0 0 0" />
    <axis xyz="0 1 0" />
    <limit lower="-1" upper="1" effort="0" velocity="0" />
  </joint>
  <link name="base_y_link" />
  <joint name="base_z" type="prismatic">
    <parent link="base_y_link" />
    <child link="base" />
    <origin xyz="0 0 0" rpy="0 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-1" upper="1" effort="0" velocity="0" />
  </joint>
  <link name="base">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="10.2" />
      <inertia ixx="0.085" ixy="0" ixz="0" iyy="0.085" iyz="0" izz="0.153" />
    </inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base" />
    <child link="link1" />
    <origin xyz="0 0 0.176" rpy="0 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-2.96706" upper="2.96706" effort="82" velocity="1.48353" />
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 -0.024 0.096" rpy="0 0 0" />
      <mass value="1.844280" />
      <inertia ixx="0.00682383" ixy="0" ixz="0" iyy="0.00676236" iyz="0" izz="0.00252052" />
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1" />
    <child link="link2" />
    <origin xyz="0 0 0.162" rpy="0 0 0" />
    <axis xyz="0 1 0" />
    <limit lower="-2.0944" upper="2.0944" effort="82" velocity="1.48353" />
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="-0.00024 0.0336 0.0472" rpy="0 0 0" />
      <mass value="2.033190" />
      <inertia ixx="0.00625006" ixy="0" ixz="0" iyy="0.00225412" iyz="0" izz="0.00622957" />
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2" />
    <child link="link3" />
    <origin xyz="0 0 0.1636" rpy="0 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-2.96706" upper="2.96706" effort="45" velocity="1.745329" />
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0.024 0.104" rpy="0 0 0" />
      <mass value="1.120656" />
      <inertia ixx="0.005123" ixy="0" ixz="0" iyy="0.00487709" iyz="0" izz="0.00155739" />
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3" />
    <child link="link4" />
    <origin xyz="0 0 0.1724" rpy="0 0 0" />
    <axis xyz="0 1 0" />
    <limit lower="-2.0944" upper="2.0944" effort="45" velocity="1.308997" />
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 -0.0272 0.0536" rpy="0 0 0" />
      <mass value="1.120656" />
      <inertia ixx="0.00348364" ixy="0" ixz="0" iyy="0.00122952" iyz="0" izz="0.00336069" />
    </inertial>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4" />
    <child link="link5" />
    <origin xyz="0 0 0.1476" rpy="0 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-2.96706" upper="2.96706" effort="28" velocity="2.268928" />
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="-0.00008 -0.0168 0.0608" rpy="0 0 0" />
      <mass value="1.120656" />
      <inertia ixx="0.0020492" ixy="0" ixz="0" iyy="0.0017828" iyz="0" izz="0.000920091" />
    </inertial>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5" />
    <child link="link6" />
    <origin xyz="0 0 0.1724" rpy="0 0 0" />
    <axis xyz="0 1 0" />
    <limit lower="-2.0944" upper="2.0944" effort="10" velocity="2.356194" />
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0.00032 0.00048" rpy="0 0 0" />
      <mass value="0.576337" />
      <inertia ixx="0.00100411" ixy="0" ixz="0" iyy="0.000737712" iyz="0" izz="0.000963124" />
    </inertial>
  </link>
  <joint name="joint7" type="revolute">
    <parent link="link6" />
    <child link="link7" />
    <origin xyz="0 0 0.0648" rpy="0 0 0" />
    <axis xyz="0 0 1" />
    <limit lower="-3.05433" upper="3.05433" effort="10" velocity="2.356194" />
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0 0 0.016" rpy="0 0 0" />
      <mass value="0.384225" />
      <inertia ixx="0.00020492" ixy="0" ixz="0" iyy="0.00020492" iyz="0" izz="0.00020492" />
    </inertial>
  </link>
  <joint name="ee_joint" type="fixed">
    <parent link="link7" />
    <child link="ee" />
    <origin xyz="0 0 0.036" rpy="0 0 0" />
  </joint>
  <link name="ee" />
</robot>
