<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flame_bringup</name>
  <version>0.1.0</version>
  <description>FLAME command line: bootstrap helpers, ros2-run resolution, demo and benchmarks.</description>
  <maintainer email="maintainers@flame-ros.dev">FLAME-ROS maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>flame_msgs</exec_depend>
  <exec_depend>flame_transport</exec_depend>
  <exec_depend>flame_sim</exec_depend>
  <exec_depend>flame_learning</exec_depend>
  <exec_depend>flame_client</exec_depend>
  <exec_depend>flame_server</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
