"""openpano_ros: calibrated multi-fisheye ERP panoramas for ROS 2."""
__version__ = "0.1.0"
