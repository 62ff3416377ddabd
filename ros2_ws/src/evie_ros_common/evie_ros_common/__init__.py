"""ROS plumbing shared by the EVIE nodes (evie_ros_common)."""
