"""The ROS-free model layer of EVIE (evie_model): what the simulator, the estimator and the
controller share, and nothing of any one of them. numpy, scipy and yaml only; no rclpy."""
