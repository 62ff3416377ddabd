"""Seeing a run while it happens: a Foxglove WebSocket bridge from the ROS graph (`live`)."""
