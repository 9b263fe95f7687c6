<?xml version="1.0"?>
<robot name="puma560_paper_eq25z">
  <link name="world"/>
  <joint name="joint1" type="revolute">
    <parent link="world"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 -0 1.5707963267948966"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.7925268031909272" upper="2.7925268031909272" effort="100" velocity="1"/>
  </joint>
  <link name="link1"/>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.67183000000000004" rpy="1.5707963267948966 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.78539816339744828" upper="3.9269908169872414" effort="100" velocity="1"/>
  </joint>
  <link name="link2"/>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.43180000000000002 0 0" rpy="0 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.9269908169872414" upper="0.78539816339744828" effort="100" velocity="1"/>
  </joint>
  <link name="link3"/>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.020320000000000001 0 0.14909" rpy="-1.5707963267948966 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.9198621771937625" upper="2.9670597283903604" effort="100" velocity="1"/>
  </joint>
  <link name="link4"/>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.43307000000000001" rpy="1.5707963267948966 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7453292519943295" upper="1.7453292519943295" effort="100" velocity="1"/>
  </joint>
  <link name="link5"/>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.6425758103049164" upper="4.6425758103049164" effort="100" velocity="1"/>
  </joint>
  <link name="link6"/>
  <joint name="tool_fixed" type="fixed">
    <parent link="link6"/>
    <child link="tool"/>
    <origin xyz="0.050000000000000003 0 0.15625" rpy="0 -0 0"/>
  </joint>
  <link name="tool"/>
</robot>
