<?xml version="1.0"?>
<robot name="zebra-zero-like">
<link name="link0"/>
<link name="link1"/>
<joint name="joint1" type="revolute"><parent link="link0"/><child link="link1"/><origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0"/><axis xyz="0 0 1"/><limit lower="-3.141592653589793" upper="3.141592653589793" effort="1" velocity="1"/></joint>
<link name="link2"/>
<joint name="joint2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/><limit lower="-3.141592653589793" upper="3.141592653589793" effort="1" velocity="1"/></joint>
<link name="link3"/>
<joint name="joint3" type="revolute"><parent link="link2"/><child link="link3"/><origin xyz="0.2794 0.0 0.0" rpy="0.0 0.0 0.0"/><axis xyz="0 0 1"/><limit lower="-3.141592653589793" upper="3.141592653589793" effort="1" velocity="1"/></joint>
<link name="link4"/>
<joint name="joint4" type="continuous"><parent link="link3"/><child link="link4"/><origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 1.5707963267948966"/><axis xyz="0 0 1"/></joint>
<link name="link5"/>
<joint name="joint5" type="revolute"><parent link="link4"/><child link="link5"/><origin xyz="0.0 0.0 0.2286" rpy="-1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/><limit lower="-3.141592653589793" upper="3.141592653589793" effort="1" velocity="1"/></joint>
<link name="link6"/>
<joint name="joint6" type="revolute"><parent link="link5"/><child link="link6"/><origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/><limit lower="-3.141592653589793" upper="3.141592653589793" effort="1" velocity="1"/></joint>
<link name="flange"/>
<joint name="flange_fixed" type="fixed"><parent link="link6"/><child link="flange"/><origin xyz="0.0 0.0 0.06" rpy="0.0 0.0 0.0"/></joint>
</robot>