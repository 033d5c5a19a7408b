<?xml version="1.0"?>
<!-- hydrojax built-in arm: a PLAUSIBLE, INVENTED model of the KAERI 6-DOF heavy-duty hydraulic
     decommissioning manipulator (R-P-R-R-R-R, 3.2 m full extension, 250 kg payload).
     No public drawing or mass data exist; every number is documented in ARM.md.
     Base frame: z up (gravity -z). Tool frame: link "tool", z axis = tool axis (out of the flange).
     Inertias: assembled from steel box sections / cylinders (parallel-axis sums), see ARM.md. -->
<robot name="kaeri_hydraulic_arm">
  <!-- fixed pedestal (its inertia does not enter the fixed-base dynamics) -->
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.25" rpy="0 0 0"/>
      <mass value="420"/>
      <inertia ixx="31.15" ixy="0" ixz="0" iyy="31.15" iyz="0" izz="44.8"/>
    </inertial>
  </link>
  <joint name="j1_base_yaw" type="revolute">
    <parent link="base_link"/>
    <child link="turret"/>
    <origin xyz="0 0 0.5" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967059728" upper="2.967059728" effort="10588.26" velocity="0.2603"/>
  </joint>
  <!-- rotating column: 400x400x10 mm box 1.6 m + slewing ring/J1 drive + lift cylinder barrel -->
  <link name="turret">
    <inertial>
      <origin xyz="-0.01635840168 0 0.5924819902" rpy="0 0 0"/>
      <mass value="320.936"/>
      <inertia ixx="90.83601541" ixy="0" ixz="1.089469552" iyy="91.5376338" iyz="0" izz="16.19835479"/>
    </inertial>
  </link>
  <joint name="j2_lift" type="prismatic">
    <parent link="turret"/>
    <child link="carriage"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1" effort="25069.91" velocity="0.0989"/>
  </joint>
  <!-- lift carriage + J3 shoulder motor and reducer -->
  <link name="carriage">
    <inertial>
      <origin xyz="0.190625 0 0" rpy="0 0 0"/>
      <mass value="160"/>
      <inertia ixx="4.411416667" ixy="0" ixz="0" iyy="6.529604167" iyz="0" izz="6.872354167"/>
    </inertial>
  </link>
  <joint name="j3_shoulder_pitch" type="revolute">
    <parent link="carriage"/>
    <child link="upper_arm"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.745329252" upper="1.047197551" effort="25941.24" velocity="0.2125"/>
  </joint>
  <!-- 1.4 m upper arm: 200x240x8 mm box + clevises + J4 elbow motor and reducer -->
  <link name="upper_arm">
    <inertial>
      <origin xyz="1.010825097 0 0" rpy="0 0 0"/>
      <mass value="168.90528"/>
      <inertia ixx="2.331249614" ixy="0" ixz="0" iyy="41.17426162" iyz="0" izz="41.28462004"/>
    </inertial>
  </link>
  <joint name="j4_elbow_pitch" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="1.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.617993878" upper="2.617993878" effort="11764.73" velocity="0.2636"/>
  </joint>
  <!-- 1.2 m forearm: 160x180x6 mm box + flange + J5 wrist-roll motor and reducer -->
  <link name="forearm">
    <inertial>
      <origin xyz="0.7595191023 0 0" rpy="0 0 0"/>
      <mass value="82.44248"/>
      <inertia ixx="0.5649136238" ixy="0" ixz="0" iyy="13.53101781" iyz="0" izz="13.49743608"/>
    </inertial>
  </link>
  <joint name="j5_wrist_roll" type="revolute">
    <parent link="forearm"/>
    <child link="wrist"/>
    <origin xyz="1.2 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.054326191" upper="3.054326191" effort="3294.13" velocity="0.4358"/>
  </joint>
  <!-- right-angle wrist housing (0.3 m along, 0.3 m down) + J6 tool-roll motor -->
  <link name="wrist">
    <inertial>
      <origin xyz="0.2292857143 0 -0.1085714286" rpy="0 0 0"/>
      <mass value="56"/>
      <inertia ixx="0.8000190476" ixy="0" ixz="0.4299428571" iyy="1.278990476" iyz="0" izz="0.7215047619"/>
    </inertial>
  </link>
  <joint name="j6_tool_roll" type="revolute">
    <parent link="wrist"/>
    <child link="tool_flange"/>
    <origin xyz="0.3 0 -0.3" rpy="3.141592654 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.108652382" upper="6.108652382" effort="941.18" velocity="0.5247"/>
  </joint>
  <!-- rotating tool flange + tool changer -->
  <link name="tool_flange">
    <inertial>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <mass value="30"/>
      <inertia ixx="0.1755" ixy="0" ixz="0" iyy="0.1755" iyz="0" izz="0.159"/>
    </inertial>
  </link>
  <joint name="tool_fixed" type="fixed">
    <parent link="tool_flange"/>
    <child link="tool"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
  </joint>
  <!-- tool frame: massless, 0.2 m out of the flange along its z axis (tool tip / grip point) -->
  <link name="tool"/>
</robot>
