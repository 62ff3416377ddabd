cmake_minimum_required(VERSION 3.8)
project(evie_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/VerticalState.msg"
  "msg/SimTruth.msg"
  "msg/GroundEffectEstimate.msg"
  "msg/PumpCommand.msg"
  "srv/ApplyForce.srv"
  "srv/StartSimulation.srv"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
