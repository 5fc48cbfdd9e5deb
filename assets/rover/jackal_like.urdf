<?xml version="1.0"?>
<!--
  Jackal-like 4-wheel skid-steer rover, written for lunar-demo (not Clearpath's model).

  Overall 0.51 (x) x 0.43 (y) x 0.25 (z) m, 17 kg, wheel radius 0.098 m,
  wheelbase 0.262 m, track 0.37 m: the values of lunar_env.config.RoverConfig
  (tests/test_rover.py checks that they agree).

  Frames: base_link has x forward, y left, z up, its origin on the axle plane
  (wheel centre height), midway between the four wheels. Overall height runs from
  the wheel bottoms (z = -0.098) to the top of the deck (z = +0.152).

  Masses: chassis 15 kg (box 0.51 x 0.30 x 0.18 m, deck included), wheels 0.5 kg
  each. Inertias are solid box / solid cylinder formulas about each link's centre
  of mass; load with pybullet.URDF_USE_INERTIA_FROM_FILE so Bullet keeps them.
  Geometry is boxes and cylinders only, so a viewer can draw it without meshes.
-->
<robot name="jackal_like">
  <material name="chassis_yellow"><color rgba="0.95 0.75 0.10 1.0"/></material>
  <material name="deck_black"><color rgba="0.12 0.12 0.12 1.0"/></material>
  <material name="wheel_grey"><color rgba="0.25 0.25 0.27 1.0"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.062" rpy="0 0 0"/>
      <mass value="15.0"/>
      <!-- solid box 0.51 x 0.30 x 0.18 m: I = m/12 (b^2 + c^2) -->
      <inertia ixx="0.1530" ixy="0" ixz="0" iyy="0.3656" iyz="0" izz="0.4376"/>
    </inertial>
    <!-- chassis tub between the wheels: bottom at z = -0.028 (0.07 m ground clearance) -->
    <visual name="chassis">
      <origin xyz="0 0 0.062" rpy="0 0 0"/>
      <geometry><box size="0.51 0.30 0.18"/></geometry>
      <material name="chassis_yellow"/>
    </visual>
    <collision name="chassis">
      <origin xyz="0 0 0.062" rpy="0 0 0"/>
      <geometry><box size="0.51 0.30 0.18"/></geometry>
    </collision>
    <!-- deck / fenders over the wheels: gives the 0.43 m overall width, top at z = 0.152 -->
    <visual name="deck">
      <origin xyz="0 0 0.147" rpy="0 0 0"/>
      <geometry><box size="0.51 0.43 0.01"/></geometry>
      <material name="deck_black"/>
    </visual>
    <collision name="deck">
      <origin xyz="0 0 0.147" rpy="0 0 0"/>
      <geometry><box size="0.51 0.43 0.01"/></geometry>
    </collision>
  </link>

  <!-- Wheels: cylinders (radius 0.098, width 0.05) turned so their axis is the link's y. -->
  <link name="front_left_wheel">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <!-- solid cylinder: I_axis = m r^2 / 2, I_across = m (3 r^2 + w^2) / 12 -->
      <inertia ixx="0.0013047" ixy="0" ixz="0" iyy="0.0024010" iyz="0" izz="0.0013047"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.098" length="0.05"/></geometry>
      <material name="wheel_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.098" length="0.05"/></geometry>
    </collision>
  </link>
  <link name="front_right_wheel">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0013047" ixy="0" ixz="0" iyy="0.0024010" iyz="0" izz="0.0013047"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.098" length="0.05"/></geometry>
      <material name="wheel_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.098" length="0.05"/></geometry>
    </collision>
  </link>
  <link name="rear_left_wheel">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0013047" ixy="0" ixz="0" iyy="0.0024010" iyz="0" izz="0.0013047"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.098" length="0.05"/></geometry>
      <material name="wheel_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.098" length="0.05"/></geometry>
    </collision>
  </link>
  <link name="rear_right_wheel">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0013047" ixy="0" ixz="0" iyy="0.0024010" iyz="0" izz="0.0013047"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.098" length="0.05"/></geometry>
      <material name="wheel_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.098" length="0.05"/></geometry>
    </collision>
  </link>

  <!-- Axles at (+-wheelbase/2, +-track/2, 0); positive rotation about +y drives forward. -->
  <joint name="front_left_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="front_left_wheel"/>
    <origin xyz="0.131 0.185 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
  </joint>
  <joint name="front_right_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="front_right_wheel"/>
    <origin xyz="0.131 -0.185 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
  </joint>
  <joint name="rear_left_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="rear_left_wheel"/>
    <origin xyz="-0.131 0.185 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
  </joint>
  <joint name="rear_right_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="rear_right_wheel"/>
    <origin xyz="-0.131 -0.185 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
  </joint>
</robot>
