<?xml version="1.0"?>
<robot name="pdx_sample_hand">
  <link name="base_link"/>
  <link name="link_1"/>
  <joint name="joint_1" type="prismatic">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="3"/>
  </joint>
  <link name="link_2"/>
  <joint name="joint_2" type="prismatic">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="3"/>
  </joint>
  <link name="link_3"/>
  <joint name="joint_3" type="prismatic">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="3"/>
  </joint>
  <link name="link_4"/>
  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="10" velocity="3"/>
  </joint>
  <link name="link_5"/>
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="10" velocity="3"/>
  </joint>
  <link name="link_6"/>
  <joint name="joint_6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="10" velocity="3"/>
  </joint>
  <link name="hand_base_link">
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="meshes/palm.obj" scale="0.1 0.1 0.1"/></geometry>
    </collision>
  </link>
  <joint name="joint_7" type="revolute">
    <parent link="link_6"/>
    <child link="hand_base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="10" velocity="3"/>
  </joint>
  <link name="index_proximal">
    <collision>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.008" length="0.045"/></geometry>
    </collision>
  </link>
  <link name="index_intermediate">
    <collision>
      <origin xyz="0 0 0.0175" rpy="0 0 0"/>
      <geometry><cylinder radius="0.007" length="0.035"/></geometry>
    </collision>
  </link>
  <joint name="index_proximal_joint" type="revolute">
    <parent link="hand_base_link"/>
    <child link="index_proximal"/>
    <origin xyz="0.03 0 0.045" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="1.7" effort="10" velocity="3"/>
  </joint>
  <joint name="index_intermediate_joint" type="revolute">
    <parent link="index_proximal"/>
    <child link="index_intermediate"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="1.7" effort="10" velocity="3"/>
    <mimic joint="index_proximal_joint" multiplier="1.0" offset="0.0"/>
  </joint>
  <link name="middle_proximal">
    <collision>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.008" length="0.045"/></geometry>
    </collision>
  </link>
  <link name="middle_intermediate">
    <collision>
      <origin xyz="0 0 0.0175" rpy="0 0 0"/>
      <geometry><cylinder radius="0.007" length="0.035"/></geometry>
    </collision>
  </link>
  <joint name="middle_proximal_joint" type="revolute">
    <parent link="hand_base_link"/>
    <child link="middle_proximal"/>
    <origin xyz="0.01 0 0.045" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="1.7" effort="10" velocity="3"/>
  </joint>
  <joint name="middle_intermediate_joint" type="revolute">
    <parent link="middle_proximal"/>
    <child link="middle_intermediate"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="1.7" effort="10" velocity="3"/>
    <mimic joint="middle_proximal_joint" multiplier="1.0" offset="0.0"/>
  </joint>
  <link name="ring_proximal">
    <collision>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.008" length="0.045"/></geometry>
    </collision>
  </link>
  <link name="ring_intermediate">
    <collision>
      <origin xyz="0 0 0.0175" rpy="0 0 0"/>
      <geometry><cylinder radius="0.007" length="0.035"/></geometry>
    </collision>
  </link>
  <joint name="ring_proximal_joint" type="revolute">
    <parent link="hand_base_link"/>
    <child link="ring_proximal"/>
    <origin xyz="-0.01 0 0.045" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="1.7" effort="10" velocity="3"/>
  </joint>
  <joint name="ring_intermediate_joint" type="revolute">
    <parent link="ring_proximal"/>
    <child link="ring_intermediate"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="1.7" effort="10" velocity="3"/>
    <mimic joint="ring_proximal_joint" multiplier="1.0" offset="0.0"/>
  </joint>
  <link name="pinky_proximal">
    <collision>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.008" length="0.045"/></geometry>
    </collision>
  </link>
  <link name="pinky_intermediate">
    <collision>
      <origin xyz="0 0 0.0175" rpy="0 0 0"/>
      <geometry><cylinder radius="0.007" length="0.035"/></geometry>
    </collision>
  </link>
  <joint name="pinky_proximal_joint" type="revolute">
    <parent link="hand_base_link"/>
    <child link="pinky_proximal"/>
    <origin xyz="-0.03 0 0.045" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="1.7" effort="10" velocity="3"/>
  </joint>
  <joint name="pinky_intermediate_joint" type="revolute">
    <parent link="pinky_proximal"/>
    <child link="pinky_intermediate"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="1.7" effort="10" velocity="3"/>
    <mimic joint="pinky_proximal_joint" multiplier="1.0" offset="0.0"/>
  </joint>
  <link name="thumb_proximal_base">
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.01"/></geometry>
    </collision>
  </link>
  <link name="thumb_proximal">
    <collision>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.009" length="0.04"/></geometry>
    </collision>
  </link>
  <link name="thumb_intermediate">
    <collision>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <geometry><cylinder radius="0.008" length="0.03"/></geometry>
    </collision>
  </link>
  <joint name="thumb_proximal_yaw_joint" type="revolute">
    <parent link="hand_base_link"/>
    <child link="thumb_proximal_base"/>
    <origin xyz="0.045 0 -0.02" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0" upper="1.3" effort="10" velocity="3"/>
  </joint>
  <joint name="thumb_proximal_pitch_joint" type="revolute">
    <parent link="thumb_proximal_base"/>
    <child link="thumb_proximal"/>
    <origin xyz="0 0 0" rpy="-1.5707963 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="0.5" effort="10" velocity="3"/>
  </joint>
  <joint name="thumb_intermediate_joint" type="revolute">
    <parent link="thumb_proximal"/>
    <child link="thumb_intermediate"/>
    <origin xyz="0 0 0.04" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="0.5" effort="10" velocity="3"/>
    <mimic joint="thumb_proximal_pitch_joint" multiplier="1.0" offset="0.0"/>
  </joint>
</robot>
