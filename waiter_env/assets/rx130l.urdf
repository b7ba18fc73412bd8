<?xml version="1.0"?>
<!--
  RX130L-class six-axis wrist-partitioned arm with a tray fixed to the flange.

  The paper (Gattringer et al.) does not publish the RX130L's geometry or inertias and no public
  URDF of it exists, so this is an arm *of its class*, built from public figures:

  Geometry (zero pose: arm straight up, "candle", as Staubli arms are zeroed)
    d1 = 0.550 m  shoulder height          public RX130 model, pdvanmeter/ROBOT_V1 robotCore/models/modelRobot.m
    a2 = 0.625 m  upper arm                public RX130 model (ibid.)
    d4 = 0.825 m  forearm, J3 to wrist W   the "L" forearm: our estimate (RX130 has 0.625 m), giving ~1.5 m
                                           reach as the paper states; RX160L's forearm is 0.925 m
    d6 = 0.110 m  wrist centre to flange   public RX130 model (ibid.)
    J4 sits 0.200 m above J3 on the forearm (roll joint close to the elbow, as on RX160 CAD).
    Axes: J1 z, J2 y, J3 y, J4 z, J5 y, J6 z. J4, J5, J6 intersect at the wrist centre W (J5 origin).

  Limits
    effort, velocity: paper Table 3 (Q_M,max in N m, qdot_max in rad/s).
    position: Staubli RX130 series data-sheet ranges: J1 +-160 deg, J2 +-137.5 deg, J3 +-142.5 deg,
              J4 +-270 deg, J5 -105/+120 deg, J6 +-270 deg.

  Masses: scaled from the ROS-Industrial staubli_rx160_support macros (base 23.1, link 1 45.4,
  link 2 51.3, link 3 19.8, link 4 27.6 for the L, link 5 0.55, link 6 0.04 kg) down to the smaller
  RX130 (x ~0.7-0.9); the RX160 wrist masses (0.55 kg, 0.04 kg) are implausibly small for a wrist
  with motors, so links 5 and 6 carry 3.0 and 0.3 kg.
  Inertias: each link as a uniform solid cylinder about its own axis (Ixx = Iyy = m(3r^2 + h^2)/12,
  Izz = m r^2 / 2), with the radius r and length h given beside each link; the tray as a uniform
  plate (I = m(b^2 + c^2)/12).
  Tray: a 0.34 m x 0.28 m x 0.01 m composite plate of 1.5 kg, mounted on a bracket so that its top
  surface contains the flange axis; the tray frame E has x along the tool axis z6 and its normal z
  along -x6, origin at the flange centre. Paper Table 2 places the cups at x = 0.14 .. 0.24 m in E.
  Payload: tray 1.5 kg + four cups (see scenarios/paper.toml) stay below the paper's 5 kg.
  No joint damping or friction here: the scenario declares the joint friction and the plant applies it.
-->
<robot name="rx130l_waiter">
  <material name="staubli_yellow"><color rgba="0.95 0.75 0.10 1"/></material>
  <material name="grey"><color rgba="0.35 0.35 0.38 1"/></material>
  <material name="tray_blue"><color rgba="0.20 0.35 0.70 1"/></material>

  <!-- pedestal 0.6 m high on the floor (z = -0.6 m) plus the base housing -->
  <link name="base_link">
    <inertial><origin xyz="0 0 -0.2"/><mass value="23.1"/>
      <inertia ixx="1.0" ixy="0" ixz="0" iyy="1.0" iyz="0" izz="0.6"/></inertial>
    <visual><origin xyz="0 0 -0.3"/><geometry><cylinder radius="0.25" length="0.6"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 -0.3"/><geometry><cylinder radius="0.25" length="0.6"/></geometry></collision>
  </link>

  <!-- link 1, shoulder housing: m 40 kg (RX160 45.4 x 0.88), cylinder r 0.20 h 0.55 -->
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/><child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.7925" upper="2.7925" effort="1126" velocity="4.3"/>
  </joint>
  <link name="link_1">
    <inertial><origin xyz="0 0 0.30"/><mass value="40.0"/>
      <inertia ixx="1.408333" ixy="0" ixz="0" iyy="1.408333" iyz="0" izz="0.8"/></inertial>
    <visual><origin xyz="0 0 0.275"/><geometry><cylinder radius="0.20" length="0.55"/></geometry><material name="staubli_yellow"/></visual>
    <collision><origin xyz="0 0 0.20"/><geometry><cylinder radius="0.20" length="0.40"/></geometry></collision>
  </link>

  <!-- link 2, upper arm: m 35 kg (RX160 51.3 x 0.68, shorter arm), cylinder r 0.12 h 0.625 -->
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <origin xyz="0 0 0.55" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.3998" upper="2.3998" effort="1126" velocity="4.3"/>
  </joint>
  <link name="link_2">
    <inertial><origin xyz="0 0 0.3125"/><mass value="35.0"/>
      <inertia ixx="1.265052" ixy="0" ixz="0" iyy="1.265052" iyz="0" izz="0.252"/></inertial>
    <visual><origin xyz="0 0 0.3125"/><geometry><cylinder radius="0.12" length="0.625"/></geometry><material name="staubli_yellow"/></visual>
    <collision><origin xyz="0 0 0.3125"/><geometry><cylinder radius="0.10" length="0.40"/></geometry></collision>
  </link>

  <!-- link 3, elbow housing: m 18 kg (RX160 19.8 x 0.9), cylinder r 0.12 h 0.25 -->
  <joint name="joint_3" type="revolute">
    <parent link="link_2"/><child link="link_3"/>
    <origin xyz="0 0 0.625" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.4871" upper="2.4871" effort="849" velocity="5.5"/>
  </joint>
  <link name="link_3">
    <inertial><origin xyz="0 0 0.08"/><mass value="18.0"/>
      <inertia ixx="0.158550" ixy="0" ixz="0" iyy="0.158550" iyz="0" izz="0.1296"/></inertial>
    <visual><origin xyz="0 0 0.08"/><geometry><cylinder radius="0.12" length="0.25"/></geometry><material name="staubli_yellow"/></visual>
  </link>

  <!-- link 4, long forearm J4 to W: m 20 kg (RX160L 27.6 x 0.72), cylinder r 0.09 h 0.625 -->
  <joint name="joint_4" type="revolute">
    <parent link="link_3"/><child link="link_4"/>
    <origin xyz="0 0 0.20" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-4.7124" upper="4.7124" effort="264" velocity="6.4"/>
  </joint>
  <link name="link_4">
    <inertial><origin xyz="0 0 0.28"/><mass value="20.0"/>
      <inertia ixx="0.691550" ixy="0" ixz="0" iyy="0.691550" iyz="0" izz="0.081"/></inertial>
    <visual><origin xyz="0 0 0.3125"/><geometry><cylinder radius="0.09" length="0.625"/></geometry><material name="staubli_yellow"/></visual>
    <collision><origin xyz="0 0 0.30"/><geometry><cylinder radius="0.08" length="0.40"/></geometry></collision>
  </link>

  <!-- link 5, wrist: m 3.0 kg, cylinder r 0.07 h 0.16; its origin is the wrist centre W -->
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/><child link="link_5"/>
    <origin xyz="0 0 0.625" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.8326" upper="2.0944" effort="615" velocity="7.5"/>
  </joint>
  <link name="link_5">
    <inertial><origin xyz="0 0 0.02"/><mass value="3.0"/>
      <inertia ixx="0.010075" ixy="0" ixz="0" iyy="0.010075" iyz="0" izz="0.00735"/></inertial>
    <visual><origin xyz="0 0 0.0"/><geometry><sphere radius="0.08"/></geometry><material name="grey"/></visual>
  </link>

  <!-- link 6, flange at d6 = 0.11 m from W: m 0.3 kg, cylinder r 0.05 h 0.04 -->
  <joint name="joint_6" type="revolute">
    <parent link="link_5"/><child link="link_6"/>
    <origin xyz="0 0 0.11" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-4.7124" upper="4.7124" effort="189" velocity="17.6"/>
  </joint>
  <link name="link_6">
    <inertial><origin xyz="0 0 -0.02"/><mass value="0.3"/>
      <inertia ixx="0.000228" ixy="0" ixz="0" iyy="0.000228" iyz="0" izz="0.000375"/></inertial>
    <visual><origin xyz="0 0 -0.02"/><geometry><cylinder radius="0.05" length="0.04"/></geometry><material name="grey"/></visual>
  </link>

  <!-- tray frame E: x along z6, z (normal) along -x6, origin at the flange centre -->
  <joint name="tray_joint" type="fixed">
    <parent link="link_6"/><child link="tray"/>
    <origin xyz="0 0 0" rpy="0 -1.5707963267948966 0"/>
  </joint>
  <!-- plate 0.34 x 0.28 x 0.01 m, 1.5 kg: Ixx = m(0.28^2+0.01^2)/12, Iyy = m(0.34^2+0.01^2)/12,
       Izz = m(0.34^2+0.28^2)/12; top surface at z = 0 in E -->
  <link name="tray">
    <inertial><origin xyz="0.17 0 -0.005"/><mass value="1.5"/>
      <inertia ixx="0.0098125" ixy="0" ixz="0" iyy="0.0144625" iyz="0" izz="0.02425"/></inertial>
    <visual><origin xyz="0.17 0 -0.005"/><geometry><box size="0.34 0.28 0.01"/></geometry><material name="tray_blue"/></visual>
    <collision><origin xyz="0.17 0 -0.005"/><geometry><box size="0.34 0.28 0.01"/></geometry></collision>
  </link>
</robot>
