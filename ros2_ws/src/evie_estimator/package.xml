<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>evie_estimator</name>
  <version>0.1.0</version>
  <description>N4SID identification of the lifted ground-effect model, its model file, the observer core, the identify command and the observer node.</description>
  <maintainer email="evie-dev@example.com">EVIE developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>evie_msgs</exec_depend>
  <exec_depend>evie_ros_common</exec_depend>
  <!-- the model forms, their file, linsys and the time base -->
  <exec_depend>evie_model</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the observer node's optional WrenchStamped external-force input -->
  <exec_depend>geometry_msgs</exec_depend>
  <!-- the tests simulate their data with the simulator; the physics EKF baseline
       (estimator: ekf) runs evie_model's plant, and nothing of the simulator ships here -->
  <test_depend>evie_sim_node</test_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-control</exec_depend>
  <exec_depend>evie_bag</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
