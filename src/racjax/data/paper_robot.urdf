<?xml version="1.0"?>
<!-- The 4-DOF human-like arm on a 1-DOF flexible waist of the RAC paper (Table I).
     Geometry: docs/theory.md, "The paper's robot" (world z up, x lateral, y forward).
     shoulder_x_link and shoulder_y_link are the massless gimbal frames of the spherical
     shoulder: they carry an explicit zero inertial (racjax accepts mass 0 only together with
     an all-zero inertia tensor). -->
<robot name="rac_paper_arm">
  <link name="world"/>
  <joint name="waist" type="continuous">
    <parent link="world"/>
    <child link="torso"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>
  <link name="torso">
    <inertial>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <mass value="20.0"/>
      <inertia ixx="0.009" ixy="0" ixz="0" iyy="0.07116" iyz="0" izz="0.07116"/>
    </inertial>
  </link>
  <joint name="shoulder_x" type="continuous">
    <parent link="torso"/>
    <child link="shoulder_x_link"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
  </joint>
  <link name="shoulder_x_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
  <joint name="shoulder_y" type="continuous">
    <parent link="shoulder_x_link"/>
    <child link="shoulder_y_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
  </joint>
  <link name="shoulder_y_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
  <joint name="shoulder_rot" type="continuous">
    <parent link="shoulder_y_link"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 -1"/>
  </joint>
  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <mass value="7.0"/>
      <inertia ixx="0.0541" ixy="0" ixz="0" iyy="0.0541" iyz="0" izz="0.00315"/>
    </inertial>
  </link>
  <joint name="elbow" type="continuous">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 -0.3" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
  </joint>
  <link name="forearm">
    <inertial>
      <origin xyz="0 0 0.125" rpy="0 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="0.0272" ixy="0" ixz="0" iyy="0.0272" iyz="0" izz="0.00225"/>
    </inertial>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="forearm"/>
    <child link="tip"/>
    <origin xyz="0 0 0.25" rpy="0 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
