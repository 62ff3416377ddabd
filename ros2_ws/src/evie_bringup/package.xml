<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>evie_bringup</name>
  <version>0.1.0</version>
  <description>Starting the EVIE stack from Python (no launch), recording to rosbag2-style MCAP, replaying bags, and reports.</description>
  <maintainer email="evie-dev@example.com">EVIE developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>evie_msgs</exec_depend>
  <exec_depend>evie_ros_common</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>evie_bag</exec_depend>
  <exec_depend>evie_model</exec_depend>
  <exec_depend>evie_sim_node</exec_depend>
  <exec_depend>evie_estimator</exec_depend>
  <exec_depend>evie_controller</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- live (the Foxglove bridge) also needs foxglove-sdk from PyPI (pip install
       foxglove-sdk==0.30.3; no rosdep key): requirements/lock.txt pins it for the venv -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
