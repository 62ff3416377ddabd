<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>evie_model</name>
  <version>0.1.0</version>
  <description>The ROS-free model layer the simulator, the estimator and the controller share:
    the lifted and dictionary-lifted model forms, their error model and model file, the
    linear-system helpers, the time base of stamped inputs, the estimate status, and the
    plant physics (parameters, ground force, drag). numpy, scipy and yaml only; no rclpy.</description>
  <maintainer email="evie-dev@example.com">EVIE developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS-free helpers only: errors, files, param_table, robot (none imports rclpy) -->
  <exec_depend>evie_ros_common</exec_depend>
  <!-- resolve_model_path finds the shipped default model through the ament index -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
