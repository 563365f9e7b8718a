<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flame_server</name>
  <version>0.1.0</version>
  <description>FLAME aggregator node hosting a Flower ServerApp over a ROS 2 grid; the FLAME protocol as its default ServerApp.</description>
  <maintainer email="maintainers@flame-ros.dev">FLAME-ROS maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>flame_msgs</exec_depend>
  <exec_depend>flame_transport</exec_depend>
  <exec_depend>flame_sim</exec_depend>
  <exec_depend>flame_learning</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>unique_identifier_msgs</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
