"""camera_group + stitcher (+ nav_bridge when `mavlink_url` is given), each with its shipped params file.

    ros2 launch openpano_ros openpano.launch.py [calib:=CAMCHAIN] [source:=synthetic|folder|v4l2|bag]
        [method:=depth] [mavlink_url:=URL_OR_LOG] [config_dir:=DIR] [namespace:=NS] [managed:=true|false]

Arguments:
  calib        Kalibr camchain for camera_group and the stitcher ('' = the installed rig); both resolve
               their camera topics from it by the same rule, so they connect for any camchain
  source       camera_group's image source
  method       the stitcher's formation method
  mavlink_url  MAVLink link or log for nav_bridge; '' (default) = no nav_bridge
  config_dir   folder with camera_group.yaml, stitcher.yaml and nav_bridge.yaml (default: the installed
               share/openpano_ros/config); copy it to set any other parameter
  namespace    namespace of the three nodes and of every topic they name relatively ('' = the root;
               drone1 gives /drone1/pano/erp ...): one rig per drone (launch/two_drones.launch.py)
  managed      true: camera_group and the stitcher start as lifecycle nodes and this launch brings them
               up in order (stitcher configure, activate, then camera_group configure, activate), as a
               lifecycle manager would
The shipped large-SHM Fast DDS profile is set for every process unless a profile variable is set already.

"""
import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration, NotEqualsSubstitution, PathJoinSubstitution
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from launch_ros.parameter_descriptions import ParameterValue
from lifecycle_msgs.msg import Transition

from launch import LaunchDescription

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
    'namespace': ('', "namespace of the nodes and their relative topics ('' = root; one rig per drone)"),
    'managed': ('false', 'true: camera_group and the stitcher are lifecycle nodes this launch configures and '
                         'activates in order (stitcher first)'),
}
MANAGED = ('stitcher', 'camera_group')  # lifecycle nodes (LifecycleNode actions), brought up in this order


def _node(executable: str, overrides: dict, **kwargs) -> Node:
    params_file = PathJoinSubstitution([LaunchConfiguration('config_dir'), PARAMS_FILES[executable]])
    values = {name: ParameterValue(LaunchConfiguration(argument), value_type=bool if name == 'managed' else str)
              for name, argument in overrides.items()}
    action = LifecycleNode if executable in MANAGED else Node  # a LifecycleNode action only acts when told to
    return action(package=PACKAGE, executable=executable, name=executable, namespace=LaunchConfiguration('namespace'),
                  output='screen', parameters=[params_file, values], **kwargs)


def _transition(node: LifecycleNode, transition_id: int) -> EmitEvent:
    return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(node), transition_id=transition_id),
                     condition=IfCondition(LaunchConfiguration('managed')))


def _bring_up(nodes: list) -> list:
    """Configure the first node; each node reaching inactive is activated, each reaching active
    configures the next: the nodes come up one after the other, in order (handlers first)."""
    actions = []
    for k, node in enumerate(nodes):
        actions.append(RegisterEventHandler(OnStateTransition(
            target_lifecycle_node=node, goal_state='inactive',
            entities=[_transition(node, Transition.TRANSITION_ACTIVATE)])))
        if k + 1 < len(nodes):
            actions.append(RegisterEventHandler(OnStateTransition(
                target_lifecycle_node=node, goal_state='active',
                entities=[_transition(nodes[k + 1], Transition.TRANSITION_CONFIGURE)])))
    return actions + [_transition(nodes[0], Transition.TRANSITION_CONFIGURE)]


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory(PACKAGE)
    defaults = {'config_dir': os.path.join(share, 'config')}
    actions = [DeclareLaunchArgument(name, default_value=defaults.get(name, default), description=description)
               for name, (default, description) in ARGUMENTS.items()]
    if not any(os.environ.get(variable) for variable in PROFILE_VARIABLES):
        profile = os.path.join(share, 'config', FASTDDS_PROFILE)
        actions += [SetEnvironmentVariable(variable, profile) for variable in PROFILE_VARIABLES]
    stitcher = _node('stitcher', {'calib': 'calib', 'method': 'method', 'managed': 'managed'})
    camera_group = _node('camera_group', {'calib': 'calib', 'source': 'source', 'managed': 'managed'})
    actions += [
        stitcher, camera_group,
        _node('nav_bridge', {'mavlink_url': 'mavlink_url'},
              condition=IfCondition(NotEqualsSubstitution(LaunchConfiguration('mavlink_url'), ''))),
        *_bring_up([stitcher, camera_group]),
    ]
    return LaunchDescription(actions)
