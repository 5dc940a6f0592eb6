<?xml version="1.0"?>
<!-- racjax test robot: a 7-joint arm (shoulder 3 axes, elbow, wrist 3 axes) on a 2-joint
     flexible base (m = 2 passive visco-elastic joints).
     Passive parameters (stiffness N m/rad, damping N m s/rad), as used by tests/conftest.py:
       waist: (3.0e4, 2.0)   vertical axis z, continuous
       tilt:  (5.0e4, 3.0)   lateral tilt about x, revolute
     Tip frame: "tip".  World z up, gravity -9.81 z.
     Deliberately general: full inertia tensors with off-diagonal terms, non-zero inertial
     origins, rpy joint origins, a fixed mount with its own mass between base and arm, a fixed
     tool link with mass after the last moving joint, one unaligned joint axis (j7), mixed
     continuous and revolute joints. Not a shoulder-elbow arm for arm-angle IK (7 active). -->
<robot name="arm7_base2">
  <link name="world"/>

  <joint name="waist" type="continuous">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>
  <link name="base_link">
    <inertial>
      <origin xyz="0.01 0.02 0.15" rpy="0 0 0"/>
      <mass value="15.0"/>
      <inertia ixx="0.280262" ixy="0.0053864" ixz="-0.054974" iyy="0.280725" iyz="0.00315935" izz="0.139014"/>
    </inertial>
  </link>

  <joint name="tilt" type="revolute">
    <parent link="base_link"/>
    <child link="torso"/>
    <origin xyz="0 0 0.3" rpy="0 0 0.1"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.3" upper="0.3" effort="1000" velocity="1"/>
  </joint>
  <link name="torso">
    <inertial>
      <origin xyz="0 0.03 0.2" rpy="0.1 0 -0.2"/>
      <mass value="12.0"/>
      <inertia ixx="0.240825" ixy="0.0127243" ixz="0.0311437" iyy="0.219095" iyz="-0.0189861" izz="0.10008"/>
    </inertial>
  </link>

  <joint name="mount_joint" type="fixed">
    <parent link="torso"/>
    <child link="mount"/>
    <origin xyz="0.1 0.05 0.4" rpy="0.1 -0.2 0.3"/>
  </joint>
  <link name="mount">
    <inertial>
      <origin xyz="0.02 0 0.03" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.00392118" ixy="0.000331959" ixz="5.89134e-06" iyy="0.00342149" iyz="0.000709425" izz="0.00465733"/>
    </inertial>
  </link>

  <joint name="j1" type="continuous">
    <parent link="mount"/>
    <child link="link1"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0.01 0.05" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.0197104" ixy="-0.000275147" ixz="0.00148898" iyy="0.0180383" iyz="-0.000472545" izz="0.0102514"/>
    </inertial>
  </link>

  <joint name="j2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.1" rpy="0 0 0.2"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="100" velocity="2"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.01 0 0.08" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.0299578" ixy="0.00017778" ixz="0.00094598" iyy="0.0272419" iyz="-0.0038152" izz="0.00880031"/>
    </inertial>
  </link>

  <joint name="j3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="100" velocity="2"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 -0.01 0.17" rpy="0 0.05 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.0391217" ixy="-0.00029818" ixz="-0.0138263" iyy="0.0430068" iyz="-0.00179775" izz="0.0118715"/>
    </inertial>
  </link>

  <joint name="j4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0 0.35" rpy="0.05 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="80" velocity="2"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0.005 0 0.12" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.0267901" ixy="0.00138274" ixz="-0.00833898" iyy="0.0282269" iyz="0.00423691" izz="0.00798298"/>
    </inertial>
  </link>

  <joint name="j5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="40" velocity="3"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0 0.005 0.1" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.00774546" ixy="-0.000398483" ixz="-0.00105901" iyy="0.00727295" iyz="-0.00124994" izz="0.00198159"/>
    </inertial>
  </link>

  <joint name="j6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0.02" rpy="0 0.1 -0.15"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="20" velocity="3"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.00119983" ixy="-4.21768e-06" ixz="-5.08637e-06" iyy="0.00107379" iyz="-6.75259e-05" izz="0.000926389"/>
    </inertial>
  </link>

  <joint name="j7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0 0 0.06" rpy="0 0 0"/>
    <axis xyz="0 0.6 0.8"/>
    <limit lower="-3.0" upper="3.0" effort="10" velocity="4"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.000597952" ixy="6.60715e-06" ixz="-1.90205e-05" iyy="0.000578686" iyz="6.13586e-05" izz="0.000423362"/>
    </inertial>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="link7"/>
    <child link="tool"/>
    <origin xyz="0 0 0.05" rpy="0.3 0 0.2"/>
  </joint>
  <link name="tool">
    <inertial>
      <origin xyz="0 0.01 0.04" rpy="0.2 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.00076844" ixy="-2.79781e-05" ixz="9.04955e-05" iyy="0.000711434" iyz="-3.83184e-05" izz="0.000320126"/>
    </inertial>
  </link>

  <joint name="tip_joint" type="fixed">
    <parent link="tool"/>
    <child link="tip"/>
    <origin xyz="0.01 0 0.1" rpy="0 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
