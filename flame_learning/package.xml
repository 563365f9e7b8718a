<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flame_learning</name>
  <version>0.1.0</version>
  <description>FLAME's learning side: the BC policy, demonstration bags and the dataset read from them, local training and metrics, the policy in the loop, and central evaluation with rollouts.</description>
  <maintainer email="maintainers@flame-ros.dev">FLAME-ROS maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>flame_transport</exec_depend>
  <exec_depend>flame_sim</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
