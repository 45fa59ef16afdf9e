<?xml version="1.0"?>
<!--
  arm7: a 7-DOF serial arm with KUKA LBR iiwa 14 R820-like proportions, written for hocp
  (no meshes, no collision geometry; fixed base at the world origin, z up).

  Sources (all values approximate; this is not a model of a particular robot):
  - Kinematics (joint offsets, axes): the LBR iiwa 14 R820 data sheet dimensions,
    base to shoulder 0.360 m (0.1575 + 0.2025), shoulder to elbow 0.420 m
    (0.2045 + 0.2155), elbow to wrist 0.400 m (0.1845 + 0.2155), wrist to flange
    0.126 m (0.081 + 0.045); alternating z / y axes as in the public iiwa URDFs
    (e.g. Drake's manipulation/models/iiwa_description, BSD-3).
  - Joint ranges +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg; maximum torques
    320, 320, 176, 176, 110, 40, 40 N m; maximum speeds 85, 85, 100, 75, 130, 135, 135
    deg/s: the same data sheet.
  - Link masses, centres of mass and (diagonal, centroidal) inertias: the values of the
    public Drake iiwa14 URDF cited above, which its authors state are adjusted from (and
    heavier than) KUKA's CAD values; total moving mass 25.5 kg (the data sheet gives
    about 30 kg for the whole robot including the base).
  - Joint viscous damping 0.05 N m s/rad per joint, chosen for hocp: the public URDF's
    0.5 gives the light wrist (joint 7) a 2 ms time constant (eigenvalue -520 1/s of
    da/dx), too stiff for the 10 ms Euler steps of the studies; 0.05 gives -52 1/s.
  docs/plants.md lists every number with its source.
-->
<robot name="arm7">
  <link name="base"/>
  <joint name="base_fixed" type="fixed">
    <parent link="base"/>
    <child link="link0"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="link0">
    <inertial>
      <origin xyz="-0.1 0 0.07" rpy="0 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03"/>
    </inertial>
  </link>

  <joint name="j1" type="revolute">
    <parent link="link0"/>
    <child link="link1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597" upper="2.9670597" effort="320" velocity="1.4835299"/>
    <dynamics damping="0.05"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 -0.03 0.12" rpy="0 0 0"/>
      <mass value="5.76"/>
      <inertia ixx="0.033" ixy="0" ixz="0" iyy="0.0333" iyz="0" izz="0.0123"/>
    </inertial>
  </link>

  <joint name="j2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.2025" rpy="1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0943951" upper="2.0943951" effort="320" velocity="1.4835299"/>
    <dynamics damping="0.05"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.0003 0.059 0.042" rpy="0 0 0"/>
      <mass value="6.35"/>
      <inertia ixx="0.0305" ixy="0" ixz="0" iyy="0.0304" iyz="0" izz="0.011"/>
    </inertial>
  </link>

  <joint name="j3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0.2045 0" rpy="1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597" upper="2.9670597" effort="176" velocity="1.7453293"/>
    <dynamics damping="0.05"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0.03 0.13" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.025" ixy="0" ixz="0" iyy="0.0238" iyz="0" izz="0.0076"/>
    </inertial>
  </link>

  <joint name="j4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0943951" upper="2.0943951" effort="176" velocity="1.3089969"/>
    <dynamics damping="0.05"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 0.067 0.034" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.017" ixy="0" ixz="0" iyy="0.0164" iyz="0" izz="0.006"/>
    </inertial>
  </link>

  <joint name="j5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0.1845 0" rpy="-1.5707963267948966 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597" upper="2.9670597" effort="110" velocity="2.2689280"/>
    <dynamics damping="0.05"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0.0001 0.021 0.076" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.0087" iyz="0" izz="0.00449"/>
    </inertial>
  </link>

  <joint name="j6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0943951" upper="2.0943951" effort="40" velocity="2.3561945"/>
    <dynamics damping="0.05"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0.0006 0.0004" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.0049" ixy="0" ixz="0" iyy="0.0047" iyz="0" izz="0.0036"/>
    </inertial>
  </link>

  <joint name="j7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0 0.081 0" rpy="-1.5707963267948966 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0543262" upper="3.0543262" effort="40" velocity="2.3561945"/>
    <dynamics damping="0.05"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>

  <!-- the hand: the tool flange, 0.045 m beyond the joint-7 frame along its axis -->
  <joint name="ee_fixed" type="fixed">
    <parent link="link7"/>
    <child link="ee"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>
  <link name="ee"/>
</robot>
