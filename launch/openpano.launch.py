"""camera_group + stitcher (+ nav_bridge when `mavlink_url` is given), each with its shipped params file.

    ros2 launch openpano_ros openpano.launch.py [calib:=CAMCHAIN] [source:=synthetic|folder|v4l2|bag]
        [method:=depth] [mavlink_url:=URL_OR_LOG] [config_dir:=DIR]

Arguments:
  calib        Kalibr camchain for camera_group and the stitcher ('' = the installed rig); both resolve
               their camera topics from it by the same rule, so they connect for any camchain
  source       camera_group's image source
  method       the stitcher's formation method
  mavlink_url  MAVLink link or log for nav_bridge; '' (default) = no nav_bridge
  config_dir   folder with camera_group.yaml, stitcher.yaml and nav_bridge.yaml (default: the installed
               share/openpano_ros/config); copy it to set any other parameter
The shipped large-SHM Fast DDS profile is set for every process unless a profile variable is set already.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, NotEqualsSubstitution, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

PACKAGE = 'openpano_ros'
PARAMS_FILES = {'camera_group': 'camera_group.yaml', 'stitcher': 'stitcher.yaml', 'nav_bridge': 'nav_bridge.yaml'}
FASTDDS_PROFILE = 'fastdds_large_shm.xml'
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
ARGUMENTS = {  # name: (default, description)
    'calib': ('', "Kalibr camchain for camera_group and the stitcher ('' = the installed rig)"),
    'source': ('synthetic', "camera_group image source: 'synthetic', 'folder', 'v4l2' or 'bag'"),
    'method': ('depth', "stitcher formation method: depth (per-pixel depth in the overlaps), ours (the paper's "
                        'radii), per_seam, global_radius, fixed_radius or fixed_feather'),
    'mavlink_url': ('', "nav_bridge MAVLink link or log (udpin:/udpout:/tcp: URL, serial device, .tlog/.bin); "
                        "'' = no nav_bridge"),
    'config_dir': (None, 'folder of camera_group.yaml, stitcher.yaml and nav_bridge.yaml (default: the installed '
                         'share/openpano_ros/config)'),
}


def _node(executable: str, overrides: dict, **kwargs) -> Node:
    params_file = PathJoinSubstitution([LaunchConfiguration('config_dir'), PARAMS_FILES[executable]])
    values = {name: ParameterValue(LaunchConfiguration(argument), value_type=str)
              for name, argument in overrides.items()}
    return Node(package=PACKAGE, executable=executable, name=executable, output='screen',
                parameters=[params_file, values], **kwargs)


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory(PACKAGE)
    defaults = {'config_dir': os.path.join(share, 'config')}
    actions = [DeclareLaunchArgument(name, default_value=defaults.get(name, default), description=description)
               for name, (default, description) in ARGUMENTS.items()]
    if not any(os.environ.get(variable) for variable in PROFILE_VARIABLES):
        profile = os.path.join(share, 'config', FASTDDS_PROFILE)
        actions += [SetEnvironmentVariable(variable, profile) for variable in PROFILE_VARIABLES]
    actions += [
        _node('camera_group', {'calib': 'calib', 'source': 'source'}),
        _node('stitcher', {'calib': 'calib', 'method': 'method'}),
        _node('nav_bridge', {'mavlink_url': 'mavlink_url'},
              condition=IfCondition(NotEqualsSubstitution(LaunchConfiguration('mavlink_url'), ''))),
    ]
    return LaunchDescription(actions)
