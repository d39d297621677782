<?xml version="1.0"?>
<robot name="mgwarp_dual_arm">
  <link name="torso">
    <inertial><origin xyz="0 0 0.9"/><mass value="20"/><inertia ixx="0.4875" ixy="0" ixz="0" iyy="0.3915" iyz="0" izz="0.204"/></inertial>
    <collision><origin xyz="0 0 0.9"/><geometry><box size="0.18 0.3 0.45"/></geometry></collision>
  </link>
  <link name="head">
    <inertial><origin xyz="0 0 0"/><mass value="3"/><inertia ixx="0.00972" ixy="0" ixz="0" iyy="0.00972" iyz="0" izz="0.00972"/></inertial>
    <collision><geometry><sphere radius="0.09"/></geometry></collision>
  </link>
  <joint name="neck" type="fixed"><parent link="torso"/><child link="head"/><origin xyz="0 0 1.235"/></joint>
  <link name="left_shoulder">
    <inertial><origin xyz="0 0 0"/><mass value="1.5"/><inertia ixx="0.00216" ixy="0" ixz="0" iyy="0.00216" iyz="0" izz="0.00216"/></inertial>
    <collision><geometry><sphere radius="0.06"/></geometry></collision>
  </link>
  <link name="left_upper_arm_top">
    <inertial><origin xyz="0 0 -0.0925"/><mass value="0.8"/><inertia ixx="0.000701667" ixy="0" ixz="0" iyy="0.000701667" iyz="0" izz="0.001"/></inertial>
    <collision><origin xyz="0 0 -0.0925"/><geometry><cylinder radius="0.05" length="0.055"/></geometry></collision>
  </link>
  <link name="left_upper_arm">
    <inertial><origin xyz="0 0 -0.09"/><mass value="1.5"/><inertia ixx="0.00480937" ixy="0" ixz="0" iyy="0.00480937" iyz="0" izz="0.00151875"/></inertial>
    <collision><origin xyz="0 0 -0.09"/><geometry><cylinder radius="0.045" length="0.09"/></geometry></collision>
    <collision><origin xyz="0 0 -0.045"/><geometry><sphere radius="0.045"/></geometry></collision>
    <collision><origin xyz="0 0 -0.135"/><geometry><sphere radius="0.045"/></geometry></collision>
  </link>
  <link name="left_forearm">
    <inertial><origin xyz="0 0 -0.07"/><mass value="0.8"/><inertia ixx="0.00162667" ixy="0" ixz="0" iyy="0.00162667" iyz="0" izz="0.00064"/></inertial>
    <collision><origin xyz="0 0 -0.07"/><geometry><cylinder radius="0.04" length="0.06"/></geometry></collision>
    <collision><origin xyz="0 0 -0.04"/><geometry><sphere radius="0.04"/></geometry></collision>
    <collision><origin xyz="0 0 -0.1"/><geometry><sphere radius="0.04"/></geometry></collision>
  </link>
  <link name="left_wrist">
    <inertial><origin xyz="0 0 -0.05"/><mass value="0.4"/><inertia ixx="0.000455833" ixy="0" ixz="0" iyy="0.000455833" iyz="0" izz="0.000245"/></inertial>
    <collision><origin xyz="0 0 -0.05"/><geometry><cylinder radius="0.035" length="0.03"/></geometry></collision>
    <collision><origin xyz="0 0 -0.035"/><geometry><sphere radius="0.035"/></geometry></collision>
    <collision><origin xyz="0 0 -0.065"/><geometry><sphere radius="0.035"/></geometry></collision>
  </link>
  <link name="left_wrist_pitch_link">
    <inertial><origin xyz="0 0 0"/><mass value="0.2"/><inertia ixx="7.2e-05" ixy="0" ixz="0" iyy="7.2e-05" iyz="0" izz="7.2e-05"/></inertial>
    <collision><geometry><sphere radius="0.03"/></geometry></collision>
  </link>
  <link name="left_hand">
    <inertial><origin xyz="0 0 -0.07"/><mass value="0.5"/><inertia ixx="0.000754167" ixy="0" ixz="0" iyy="0.000520833" iyz="0" izz="0.000441667"/></inertial>
    <collision><origin xyz="0 0 -0.07"/><geometry><box size="0.05 0.09 0.1"/></geometry></collision>
  </link>
  <joint name="left_shoulder_pitch" type="revolute">
    <parent link="torso"/><child link="left_shoulder"/>
    <origin xyz="0 0.23 1.1" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="1" effort="80" velocity="3.0"/>
  </joint>
  <joint name="left_shoulder_roll" type="revolute">
    <parent link="left_shoulder"/><child link="left_upper_arm_top"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.9" upper="2" effort="80" velocity="3.0"/>
  </joint>
  <joint name="left_shoulder_yaw" type="revolute">
    <parent link="left_upper_arm_top"/><child link="left_upper_arm"/>
    <origin xyz="0 0 -0.12" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="80" velocity="3.0"/>
  </joint>
  <joint name="left_elbow" type="revolute">
    <parent link="left_upper_arm"/><child link="left_forearm"/>
    <origin xyz="0 0 -0.18" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.4" upper="0" effort="80" velocity="3.0"/>
  </joint>
  <joint name="left_wrist_yaw" type="revolute">
    <parent link="left_forearm"/><child link="left_wrist"/>
    <origin xyz="0 0 -0.14" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="80" velocity="3.0"/>
  </joint>
  <joint name="left_wrist_pitch" type="revolute">
    <parent link="left_wrist"/><child link="left_wrist_pitch_link"/>
    <origin xyz="0 0 -0.14" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.2" upper="1.2" effort="80" velocity="3.0"/>
  </joint>
  <joint name="left_wrist_roll" type="revolute">
    <parent link="left_wrist_pitch_link"/><child link="left_hand"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="80" velocity="3.0"/>
  </joint>
  <link name="right_shoulder">
    <inertial><origin xyz="0 0 0"/><mass value="1.5"/><inertia ixx="0.00216" ixy="0" ixz="0" iyy="0.00216" iyz="0" izz="0.00216"/></inertial>
    <collision><geometry><sphere radius="0.06"/></geometry></collision>
  </link>
  <link name="right_upper_arm_top">
    <inertial><origin xyz="0 0 -0.0925"/><mass value="0.8"/><inertia ixx="0.000701667" ixy="0" ixz="0" iyy="0.000701667" iyz="0" izz="0.001"/></inertial>
    <collision><origin xyz="0 0 -0.0925"/><geometry><cylinder radius="0.05" length="0.055"/></geometry></collision>
  </link>
  <link name="right_upper_arm">
    <inertial><origin xyz="0 0 -0.09"/><mass value="1.5"/><inertia ixx="0.00480937" ixy="0" ixz="0" iyy="0.00480937" iyz="0" izz="0.00151875"/></inertial>
    <collision><origin xyz="0 0 -0.09"/><geometry><cylinder radius="0.045" length="0.09"/></geometry></collision>
    <collision><origin xyz="0 0 -0.045"/><geometry><sphere radius="0.045"/></geometry></collision>
    <collision><origin xyz="0 0 -0.135"/><geometry><sphere radius="0.045"/></geometry></collision>
  </link>
  <link name="right_forearm">
    <inertial><origin xyz="0 0 -0.07"/><mass value="0.8"/><inertia ixx="0.00162667" ixy="0" ixz="0" iyy="0.00162667" iyz="0" izz="0.00064"/></inertial>
    <collision><origin xyz="0 0 -0.07"/><geometry><cylinder radius="0.04" length="0.06"/></geometry></collision>
    <collision><origin xyz="0 0 -0.04"/><geometry><sphere radius="0.04"/></geometry></collision>
    <collision><origin xyz="0 0 -0.1"/><geometry><sphere radius="0.04"/></geometry></collision>
  </link>
  <link name="right_wrist">
    <inertial><origin xyz="0 0 -0.05"/><mass value="0.4"/><inertia ixx="0.000455833" ixy="0" ixz="0" iyy="0.000455833" iyz="0" izz="0.000245"/></inertial>
    <collision><origin xyz="0 0 -0.05"/><geometry><cylinder radius="0.035" length="0.03"/></geometry></collision>
    <collision><origin xyz="0 0 -0.035"/><geometry><sphere radius="0.035"/></geometry></collision>
    <collision><origin xyz="0 0 -0.065"/><geometry><sphere radius="0.035"/></geometry></collision>
  </link>
  <link name="right_wrist_pitch_link">
    <inertial><origin xyz="0 0 0"/><mass value="0.2"/><inertia ixx="7.2e-05" ixy="0" ixz="0" iyy="7.2e-05" iyz="0" izz="7.2e-05"/></inertial>
    <collision><geometry><sphere radius="0.03"/></geometry></collision>
  </link>
  <link name="right_hand">
    <inertial><origin xyz="0 0 -0.07"/><mass value="0.5"/><inertia ixx="0.000754167" ixy="0" ixz="0" iyy="0.000520833" iyz="0" izz="0.000441667"/></inertial>
    <collision><origin xyz="0 0 -0.07"/><geometry><box size="0.05 0.09 0.1"/></geometry></collision>
  </link>
  <joint name="right_shoulder_pitch" type="revolute">
    <parent link="torso"/><child link="right_shoulder"/>
    <origin xyz="0 -0.23 1.1" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="1" effort="80" velocity="3.0"/>
  </joint>
  <joint name="right_shoulder_roll" type="revolute">
    <parent link="right_shoulder"/><child link="right_upper_arm_top"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-2" upper="0.9" effort="80" velocity="3.0"/>
  </joint>
  <joint name="right_shoulder_yaw" type="revolute">
    <parent link="right_upper_arm_top"/><child link="right_upper_arm"/>
    <origin xyz="0 0 -0.12" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="80" velocity="3.0"/>
  </joint>
  <joint name="right_elbow" type="revolute">
    <parent link="right_upper_arm"/><child link="right_forearm"/>
    <origin xyz="0 0 -0.18" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.4" upper="0" effort="80" velocity="3.0"/>
  </joint>
  <joint name="right_wrist_yaw" type="revolute">
    <parent link="right_forearm"/><child link="right_wrist"/>
    <origin xyz="0 0 -0.14" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="80" velocity="3.0"/>
  </joint>
  <joint name="right_wrist_pitch" type="revolute">
    <parent link="right_wrist"/><child link="right_wrist_pitch_link"/>
    <origin xyz="0 0 -0.14" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.2" upper="1.2" effort="80" velocity="3.0"/>
  </joint>
  <joint name="right_wrist_roll" type="revolute">
    <parent link="right_wrist_pitch_link"/><child link="right_hand"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="80" velocity="3.0"/>
  </joint>
</robot>
