"""ROS-free core: geometry, image formation, time association and metrics (numpy + OpenCV only)."""
