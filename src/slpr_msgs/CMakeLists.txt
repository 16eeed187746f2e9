cmake_minimum_required(VERSION 3.8)
project(slpr_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(shape_msgs REQUIRED)
find_package(nav_msgs REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Port.msg"
  "msg/PipeTask.msg"
  "msg/Obstacle.msg"
  "msg/ObstacleUpdate.msg"
  "msg/EnvironmentEvent.msg"
  "msg/PotentialTable.msg"
  "msg/ObstacleSet.msg"
  "msg/PipeRoute.msg"
  "msg/LayoutQueue.msg"
  "srv/ClaimTask.srv"
  "action/RoutePipe.action"
  DEPENDENCIES std_msgs geometry_msgs shape_msgs nav_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
