cmake_minimum_required(VERSION 3.16)
project(flame_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Tensor.msg"
  "msg/ArrayRecord.msg"
  "msg/Bytes.msg"
  "msg/Value.msg"
  "msg/NamedValue.msg"
  "msg/MetricRecord.msg"
  "msg/ConfigRecord.msg"
  "msg/RecordDict.msg"
  "msg/Header.msg"
  "msg/Error.msg"
  "msg/FlowerMessage.msg"
  "msg/GlobalModel.msg"
  "msg/Update.msg"
  "msg/Heartbeat.msg"
  "msg/UpdateVerdict.msg"
  "msg/Timing.msg"
  "srv/RegisterClient.srv"
  "srv/ResetEpisode.srv"
  "action/Instruction.action"
  DEPENDENCIES builtin_interfaces action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
