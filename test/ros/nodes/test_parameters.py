"""`ros2 param list / get / describe` through the parameter services, for every node: every
parameter has a value and a type, restart-only ones are read_only, numeric ranges and string choices
are declared; the three tables themselves are complete, and the README and the params files follow them."""
import re

import pytest
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters
from rclpy.node import Node
from support.graph import Graph, overrides
from support.paths import README

from openpano_ros.core.pipeline.settings import STITCHER_SETTINGS, markdown_rows
from openpano_ros.ros.nodes import camera_group, nav_bridge
from openpano_ros.ros.nodes.camera_group import CameraGroup
from openpano_ros.ros.nodes.nav_bridge import NavBridge
from openpano_ros.ros.nodes.stitcher import Stitcher

TABLES = {'stitcher': STITCHER_SETTINGS, 'camera_group': camera_group.PARAMETERS, 'nav_bridge': nav_bridge.PARAMETERS}
ENUMERATION = re.compile(r"'[A-Za-z0-9_]+',? (or|\|) '")  # "'a' or 'b'": a fixed set of strings in prose


@pytest.mark.parametrize('kind', list(TABLES))
def test_every_parameter_has_a_type_a_description_and_its_range_or_choices(kind):
    for s in TABLES[kind]:
        element = s.element if s.kind is list else s.kind
        assert s.kind in (bool, int, float, str, list) and element in (bool, int, float, str), s.name
        assert len(s.description) > 10, s.name
        if element in (int, float):
            assert s.low is not None and s.high is not None and s.low < s.high, f'{kind}.{s.name}: no range'
        if s.allowed() is not None:
            assert element is str and all(s.check(d, kind) == d for d in ([s.default] if s.kind is str else s.default))
        elif element is str:  # free text (a path, topic, frame or id), not a set of strings in prose
            assert not ENUMERATION.search(s.description), f'{kind}.{s.name}: choices in prose only'
        assert s.check(s.default, kind) == s.default, s.name
    if kind != 'stitcher':  # nothing of camera_group and nav_bridge changes live: all read_only
        assert not any(s.runtime for s in TABLES[kind])


@pytest.mark.parametrize('kind', list(TABLES))
def test_readme_tables_follow_the_settings_tables(kind):
    table = '| parameter | default | runtime | range / choices | description |\n|---|---|---|---|---|\n'
    rows = '\n'.join(markdown_rows(TABLES[kind]))
    assert table + rows + '\n\n' in README.read_text(), f'README {kind} table differs from the settings; it is:\n{rows}'


def _call(graph, client, request):
    assert client.wait_for_service(timeout_sec=30)
    future = client.call_async(request)
    assert graph.wait_for(future.done, 30)
    return future.result()


def _dump(graph, probe, name):
    """What `ros2 param dump` reads: list, then get and describe every name."""
    names = _call(graph, probe.create_client(ListParameters, f'/{name}/list_parameters'),
                  ListParameters.Request()).result.names
    values = _call(graph, probe.create_client(GetParameters, f'/{name}/get_parameters'),
                   GetParameters.Request(names=names)).values
    descriptors = _call(graph, probe.create_client(DescribeParameters, f'/{name}/describe_parameters'),
                        DescribeParameters.Request(names=names)).descriptors
    return list(names), values, descriptors


@pytest.mark.parametrize('kind', ['stitcher', 'camera_group', 'nav_bridge'])
def test_list_get_and_describe_cover_every_parameter(small, kind, tmp_path):
    graph = Graph()
    try:
        if kind == 'stitcher':
            node = Stitcher(context=graph.ctx, parameter_overrides=overrides(dict(
                calib=small['calib'], method='fixed_feather', erp_width=160, erp_height=80, job_runner='thread',
                job_priority=10)))  # `-p job_priority:=10`: digits come as an integer
            assert node.p['job_priority'] == '10'
        elif kind == 'camera_group':
            node = CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
                calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=2, rate_hz=0.0,
                max_groups=1)))
        else:
            node = NavBridge(context=graph.ctx, parameter_overrides=overrides(dict(
                mavlink_url=str(tmp_path / 'none.tlog'))))
        graph.add(node)
        probe = graph.add(Node('param_probe', context=graph.ctx))
        graph.start()
        names, values, descriptors = _dump(graph, probe, kind)
        declared = set(node.p)
        assert declared <= set(names) and len(declared) > 10
        by_name = dict(zip(names, zip(values, descriptors)))
        for name in declared:
            value, descriptor = by_name[name]
            assert value.type != ParameterType.PARAMETER_NOT_SET, name
            assert descriptor.description, name
        for setting in TABLES[kind]:
            value, descriptor = by_name[setting.name]
            assert descriptor.read_only == (not setting.runtime), setting.name
            if setting.low is not None and (setting.element or setting.kind) is int:
                assert descriptor.integer_range[0].from_value == setting.low, setting.name
                assert descriptor.integer_range[0].to_value == setting.high, setting.name
            if setting.low is not None and (setting.element or setting.kind) is float:
                assert descriptor.floating_point_range[0].from_value == setting.low, setting.name
                assert descriptor.floating_point_range[0].to_value == setting.high, setting.name
            if setting.allowed() is not None:
                assert descriptor.additional_constraints.startswith('one of: '), setting.name
        if kind == 'stitcher':
            value, _ = by_name['image_topics']
            assert value.type == ParameterType.PARAMETER_STRING_ARRAY and list(value.string_array_value) == []
    finally:
        graph.close()
