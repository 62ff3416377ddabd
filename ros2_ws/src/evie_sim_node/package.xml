<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>evie_sim_node</name>
  <version>0.1.0</version>
  <description>Nonlinear ground-effect plant of EVIE (ground-force families, drag, pump, contact, sensors, disturbances), its analysis (equilibria, stability, linear and pseudo-linear models) and the simulator node.</description>
  <maintainer email="evie-dev@example.com">EVIE developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>evie_msgs</exec_depend>
  <exec_depend>evie_ros_common</exec_depend>
  <!-- the plant physics (parameters, ground force, drag, plant) -->
  <exec_depend>evie_model</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
