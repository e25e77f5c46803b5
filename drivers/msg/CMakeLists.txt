# oralscan_msgs: the ROS 2 interface package of OralScan's project messages.
#
# The .msg files live beside this file (drivers/msg/, where the Python package loads them into the
# rosbags typestore). rosidl wants each interface under a folder named msg/, so each is passed as
# "<base>:<relative path>" with base = the parent folder, relative path = msg/<Name>.msg.
# Build it in a ROS 2 workspace: ln -s /path/to/oralscan/drivers/msg src/oralscan_msgs; colcon build.
cmake_minimum_required(VERSION 3.8)
project(oralscan_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

get_filename_component(ORALSCAN_MSGS_BASE "${CMAKE_CURRENT_SOURCE_DIR}/.." ABSOLUTE)

rosidl_generate_interfaces(${PROJECT_NAME}
  "${ORALSCAN_MSGS_BASE}:msg/ArmStatus.msg"
  "${ORALSCAN_MSGS_BASE}:msg/ContactEvent.msg"
  "${ORALSCAN_MSGS_BASE}:msg/EStop.msg"
  "${ORALSCAN_MSGS_BASE}:msg/MemoryVoxels.msg"
  "${ORALSCAN_MSGS_BASE}:msg/PolicyStep.msg"
  "${ORALSCAN_MSGS_BASE}:msg/RuntimeStatus.msg"
  "${ORALSCAN_MSGS_BASE}:msg/SafetyEvent.msg"
  "${ORALSCAN_MSGS_BASE}:msg/ToothCoverage.msg"
  DEPENDENCIES std_msgs geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
