"""Thin ROS 2 nodes translating messages and parameters to the core."""
