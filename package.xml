<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>openpano_ros</name>
  <version>0.1.0</version>
  <description>Calibrated four-fisheye equirectangular panorama (ERP) formation, raw-view publishing and navigation association for a panoramic aerial robot.</description>
  <maintainer email="openpano@example.com">openpano_ros developers</maintainer>
  <license>MIT</license>

  <!-- ROS packages (Jazzy) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <!-- managed nodes (rclpy.lifecycle) and the launch file's lifecycle transitions -->
  <exec_depend>lifecycle_msgs</exec_depend>
  <!-- launch/openpano.launch.py and `ros2 launch` -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>

  <!-- Python libraries (rosdep keys of rosdistro's rosdep/python.yaml; -pip keys install from PyPI) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-pymavlink-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>builtin_interfaces</test_depend>
  <test_depend>rosgraph_msgs</test_depend>
  <test_depend>python3-skimage</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
