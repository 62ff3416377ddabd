<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>evie_ros_common</name>
  <version>0.1.0</version>
  <description>ROS plumbing shared by the EVIE nodes, and nothing of any one of them: parameter
    tables (a ROS-free spec, declared with ranges as ParameterDescriptors), the spin loop and
    main of a node, the loop QoS, stamp conversions, diagnostics, ROS_DOMAIN_ID reservation.</description>
  <maintainer email="evie-dev@example.com">EVIE developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the rmw struct layouts of the build, checked before the rcl take -->
  <exec_depend>evie_rmw_layout</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
