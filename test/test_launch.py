"""launch/openpano.launch.py without the `launch` package (not on PyPI): it parses, and every executable,
params file, parameter and profile it names exists; with launch_ros installed, it also builds."""
import ast
import importlib.util
from pathlib import Path

import pytest
import yaml
from support.launch_file import LAUNCH_FILE, launch_names

from openpano_ros.core.pipeline.settings import SETTINGS
from openpano_ros.ros.nodes import camera_group, nav_bridge

REPO = Path(__file__).resolve().parents[1]
CAMERA_GROUP = {s.name: s for s in camera_group.PARAMETERS}
NODE_PARAMETERS = {'camera_group': set(CAMERA_GROUP), 'stitcher': set(SETTINGS),
                   'nav_bridge': {s.name for s in nav_bridge.PARAMETERS}}


def console_scripts() -> set[str]:
    tree = ast.parse((REPO / 'setup.py').read_text())
    entries = next(ast.literal_eval(kw.value) for node in ast.walk(tree) if isinstance(node, ast.Call)
                   for kw in node.keywords if kw.arg == 'entry_points')
    return {line.split('=')[0].strip() for line in entries['console_scripts']}


def test_launch_file_names_what_exists():
    names = launch_names()
    assert names['PACKAGE'] == 'openpano_ros'
    assert set(names['nodes']) == {'camera_group', 'stitcher', 'nav_bridge'} == set(names['PARAMS_FILES'])
    assert set(names['nodes']) <= console_scripts()
    for executable, params_file in names['PARAMS_FILES'].items():
        params = yaml.safe_load((REPO / 'config' / params_file).read_text())
        key = f'/**/{executable}'  # the node name in any namespace
        assert list(params) == [key] and 'ros__parameters' in params[key]
    assert (REPO / 'config' / names['FASTDDS_PROFILE']).is_file()
    for executable, overrides in names['nodes'].items():
        assert set(overrides) <= NODE_PARAMETERS[executable], executable
        assert set(overrides.values()) <= set(names['ARGUMENTS']), executable


def test_launch_arguments_are_few_and_documented():
    names = launch_names()
    arguments = names['ARGUMENTS']
    assert len(arguments) <= 7
    used = {argument for overrides in names['nodes'].values() for argument in overrides.values()}
    assert used | {'config_dir', 'namespace'} == set(arguments)  # namespace: of the nodes, not a parameter
    assert set(names['MANAGED']) == {'stitcher', 'camera_group'} and arguments['managed'][0] == 'false'
    assert all(overrides.get('managed') == 'managed' for name, overrides in names['nodes'].items()
               if name in names['MANAGED'])
    for name, (_, description) in arguments.items():
        assert len(description) > 20 and f'{name}:=' in names['docstring'], name
    # the defaults are the nodes' own (the launch changes nothing by itself)
    assert arguments['method'][0] == SETTINGS['method'].default
    assert arguments['source'][0] == CAMERA_GROUP['source'].default
    assert arguments['calib'][0] == CAMERA_GROUP['calib'].default == SETTINGS['calib'].default == ''


@pytest.mark.skipif(importlib.util.find_spec('launch_ros') is None,
                    reason='launch / launch_ros are not installed (they come with ROS 2, not with the PyPI wheels)')
def test_launch_description_builds(monkeypatch, tmp_path):
    from launch.actions import DeclareLaunchArgument
    from launch_ros.actions import Node

    from launch import LaunchDescription
    index = tmp_path / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    (index / 'openpano_ros').touch()  # a prefix that has the package: only its share path is formed
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    spec = importlib.util.spec_from_file_location('openpano_launch', LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    assert isinstance(description, LaunchDescription)
    entities = description.entities
    assert [e.name for e in entities if isinstance(e, DeclareLaunchArgument)] == list(module.ARGUMENTS)
    assert len([e for e in entities if isinstance(e, Node)]) == 3
