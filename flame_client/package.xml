<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flame_client</name>
  <version>0.1.0</version>
  <description>FLAME robot-client node hosting a Flower ClientApp, the demo recorder, and the BC and toy ClientApps.</description>
  <maintainer email="maintainers@flame-ros.dev">FLAME-ROS maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>flame_msgs</exec_depend>
  <exec_depend>flame_transport</exec_depend>
  <exec_depend>flame_sim</exec_depend>
  <exec_depend>flame_learning</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
