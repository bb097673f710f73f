"""Two rigs in one ROS domain, one namespace each: openpano.launch.py included twice.

    ros2 launch openpano_ros two_drones.launch.py [calib1:=CAMCHAIN] [calib2:=CAMCHAIN]

gives /drone1/pano/erp and /drone2/pano/erp (and each drone's pano/group, pano/cam{i}/image_raw,
pano/nav/pose ...): every relative topic follows its namespace, so the two stitchers never see
each other's images. Absolute rostopic entries in a camchain stay absolute: give each drone a
camchain with relative (or distinct) topics.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration

from launch import LaunchDescription

DRONES = {'drone1': 'calib1', 'drone2': 'calib2'}  # namespace: its camchain argument


def generate_launch_description() -> LaunchDescription:
    rig = os.path.join(get_package_share_directory('openpano_ros'), 'launch', 'openpano.launch.py')
    actions = [DeclareLaunchArgument(argument, default_value='', description=f"camchain of {namespace} ('' = the "
                                     'installed rig)') for namespace, argument in DRONES.items()]
    for namespace, argument in DRONES.items():
        actions.append(IncludeLaunchDescription(PythonLaunchDescriptionSource(rig), launch_arguments={
            'namespace': namespace, 'calib': LaunchConfiguration(argument)}.items()))
    return LaunchDescription(actions)
