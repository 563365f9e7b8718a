<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flame_sim</name>
  <version>0.1.0</version>
  <description>FLAME simulated robot: MuJoCo Franka Panda, the four FLAME tasks, variation factors and the sim node.</description>
  <maintainer email="maintainers@flame-ros.dev">FLAME-ROS maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>flame_msgs</exec_depend>
  <exec_depend>flame_transport</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
