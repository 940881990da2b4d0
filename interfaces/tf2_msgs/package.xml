<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!-- TFMessage only, from ros2/geometry2 tf2_msgs 0.36.4 (jazzy); built by tools/build_interfaces.py. -->
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>tf2_msgs/msg/TFMessage (/tf, /tf_static) for a pip-installed ROS 2 Jazzy</description>
  <maintainer email="dev@epipose.org">epipose developers</maintainer>
  <license>BSD-3-Clause</license>
  <url type="repository">https://github.com/ros2/geometry2/tree/jazzy/tf2_msgs</url>

  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
