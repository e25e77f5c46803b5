<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>oralscan_msgs</name>
  <version>0.1.0</version>
  <description>OralScan's project message types (the .msg files beside this file): arm and runtime status, e-stop, contact and safety events, policy steps, per-tooth coverage and memory voxels. The OralScan bus carries them as CDR on Zenoh; this package lets ROS 2 tools (ros2 topic echo, rviz2, rosbag2 through zenoh-bridge-ros2dds) decode them.</description>
  <maintainer email="oralscan@example.com">OralScan maintainers</maintainer>
  <license>Proprietary</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
