<?xml version="1.0"?>
<!-- A disc of radius 0.1 m moved in the x-y plane by two prismatic joints (x, then y),
     each over [-2, 2] m, for the web demo. The tip is the disc's centre, "body". -->
<robot name="point_robot">
  <link name="world"/>
  <joint name="x" type="prismatic">
    <parent link="world"/><child link="carriage"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2" upper="2" effort="10" velocity="1"/>
  </joint>
  <link name="carriage">
    <inertial><mass value="0.1"/><inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="y" type="prismatic">
    <parent link="carriage"/><child link="body"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="10" velocity="1"/>
  </joint>
  <link name="body">
    <inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><geometry><cylinder radius="0.1" length="0.1"/></geometry></collision>
  </link>
</robot>
