"""The nodes on a ROS graph as a drone stack runs them: two rigs in two namespaces of one domain,
managed (lifecycle) bring-up through the lifecycle_msgs services, and sim time."""

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from support.graph import Graph, overrides, stamp_of
from support.stitcher_feed import STITCHER_READY_S

from openpano_ros.ros.nodes import managed as managed_module
from openpano_ros.ros.nodes.camera_group import CameraGroup
from openpano_ros.ros.nodes.common import qos
from openpano_ros.ros.nodes.stitcher import Stitcher

SMALL = dict(method='fixed_feather', erp_width=160, erp_height=80, job_runner='thread')
SHARED = {'/diagnostics', '/tf_static', '/clock', '/parameter_events', '/rosout'}  # absolute by design


def _ns(namespace: str) -> list[str]:
    return ['--ros-args', '-r', f'__ns:={namespace}']


def _camera(graph, small, namespace=None, **params):
    return graph.add(CameraGroup(context=graph.ctx, cli_args=_ns(namespace) if namespace else None,
                                 parameter_overrides=overrides(dict(
                                     calib=small['calib'], synthetic_cache_dir=small['cache'],
                                     synthetic_groups=small['n_groups'], depth=20) | params)))


def _stitcher(graph, small, namespace=None, **params):
    return graph.add(Stitcher(context=graph.ctx, cli_args=_ns(namespace) if namespace else None,
                              parameter_overrides=overrides(dict(
                                  calib=small['calib'], input_reliability='reliable', input_depth=20, queue_size=20)
                                  | SMALL | params)))


def test_two_drones_in_one_domain_each_stitcher_gets_only_its_own_images(small):
    """The shipped rig's topics are relative: /drone1 and /drone2 each get their own camera topics,
    group and ERP; drone 1 publishes 3 groups, drone 2 publishes 6, and each stitcher receives
    exactly its own drone's images and renders exactly its own groups' stamps."""
    graph = Graph()
    try:
        probe = graph.add(Node('probe', context=graph.ctx))
        got = {f'{d}/{k}': [] for d in ('/drone1', '/drone2') for k in ('erp', 'group')}
        for topic, messages in got.items():
            probe.create_subscription(Image if topic.endswith('erp') else Header, topic.replace('/erp', '/pano/erp')
                                      .replace('/group', '/pano/group'), messages.append, qos('reliable', 50))
        stitchers = {d: _stitcher(graph, small, d) for d in ('/drone1', '/drone2')}
        groups = {'/drone1': 3, '/drone2': 6}
        cameras = {d: _camera(graph, small, d, rate_hz=10.0, max_groups=n, wait_for_subscribers=1,
                              wait_for_subscribers_s=STITCHER_READY_S) for d, n in groups.items()}
        assert cameras['/drone1'].image_topics == [f'/drone1/pano/cam{i}/image_raw' for i in range(4)]
        assert stitchers['/drone2'].input_topics == [f'/drone2/pano/cam{i}/image_raw' for i in range(4)]
        graph.start()
        assert graph.wait_for(lambda: all(len(got[f'{d}/erp']) >= n for d, n in groups.items()), STITCHER_READY_S + 60)
        assert not graph.wait_for(lambda: any(len(got[f'{d}/erp']) > n for d, n in groups.items()), 1.0)
        for drone, n in groups.items():
            assert stitchers[drone].arrived == [n] * 4  # only its own drone's images
            assert [stamp_of(m) for m in got[f'{drone}/erp']] == [stamp_of(m) for m in got[f'{drone}/group']]
        assert not {stamp_of(m) for m in got['/drone1/erp']} & {stamp_of(m) for m in got['/drone2/erp']}
        for node, drone in [(stitchers['/drone1'], 'drone1'), (cameras['/drone2'], 'drone2')]:
            names = [name for name, _ in node.get_publisher_names_and_types_by_node(node.get_name(), f'/{drone}')
                     + node.get_subscriber_names_and_types_by_node(node.get_name(), f'/{drone}')]
            assert names and all(n.startswith(f'/{drone}/') or n in SHARED for n in names), names
        assert stitchers['/drone1'].coverage_pub.topic_name == '/drone1/pano/erp/coverage'
    finally:
        graph.close()


def test_a_remap_of_the_erp_topic_moves_its_derived_topics(small):
    graph = Graph()
    try:
        stitcher = graph.add(Stitcher(context=graph.ctx, cli_args=['--ros-args', '-r', '/pano/erp:=/x/pano'],
                                      parameter_overrides=overrides(dict(calib=small['calib'], sectors=2) | SMALL)))
        camera = graph.add(CameraGroup(context=graph.ctx, cli_args=['--ros-args', '-r', 'pano/cam1/image_raw:=/c1'],
                                       parameter_overrides=overrides(dict(
                                           calib=small['calib'], synthetic_cache_dir=small['cache'],
                                           synthetic_groups=small['n_groups'], publish_compressed=True,
                                           max_groups=1))))
        assert [stitcher.erp_pub.topic_name, stitcher.erp_jpeg_pub.topic_name, stitcher.coverage_pub.topic_name] == \
            ['/x/pano', '/x/pano/compressed', '/x/pano/coverage']
        assert stitcher.sector_pubs[1][1].topic_name == '/pano/sector1/camera_info'
        assert [camera.image_pubs[1].topic_name, camera.info_pubs[1].topic_name, camera.jpeg_pubs[1].topic_name] == \
            ['/c1', '/camera_info', '/c1/compressed']
        assert camera.info_pubs[0].topic_name == '/pano/cam0/camera_info'  # the root namespace: as before
    finally:
        graph.close()


# ---------------------------------------------------------------- lifecycle

class Lifecycle:
    """A client of one managed node's lifecycle_msgs services (as `ros2 lifecycle` or a manager)."""

    def __init__(self, graph, probe, name: str) -> None:
        self.graph = graph
        self.change = probe.create_client(ChangeState, f'/{name}/change_state')
        self.get = probe.create_client(GetState, f'/{name}/get_state')

    def _call(self, client, request):
        assert client.wait_for_service(timeout_sec=30)
        future = client.call_async(request)
        assert self.graph.wait_for(future.done, 120)
        return future.result()

    def state(self) -> str:
        return self._call(self.get, GetState.Request()).current_state.label

    def transition(self, transition_id: int) -> bool:
        return self._call(self.change, ChangeState.Request(transition=Transition(id=transition_id))).success


def test_managed_bring_up_drives_every_transition(small, monkeypatch):
    """Managed stitcher and camera_group brought up in order through their services: nothing is
    built before configure, which freezes what it built out of the garbage collector; nothing flows
    before activate; deactivate stops the flow and keeps the bank (the same object on
    re-activation); cleanup frees it; shutdown finalizes."""
    freezes = []
    monkeypatch.setattr(managed_module, 'freeze_startup_objects', lambda: freezes.append(1))
    graph = Graph()
    try:
        probe = graph.add(Node('manager', context=graph.ctx))
        erps = []
        probe.create_subscription(Image, '/pano/erp', erps.append, qos('reliable', 50))
        stitcher = _stitcher(graph, small, managed=True)
        camera = _camera(graph, small, managed=True, rate_hz=10.0)
        assert stitcher.pipeline is None and camera.source is None and not freezes  # nothing before configure
        graph.start()
        lc_stitcher, lc_camera = Lifecycle(graph, probe, 'stitcher'), Lifecycle(graph, probe, 'camera_group')
        assert lc_stitcher.state() == lc_camera.state() == 'unconfigured'

        assert lc_stitcher.transition(Transition.TRANSITION_CONFIGURE) and lc_stitcher.state() == 'inactive'
        assert len(freezes) == 1
        bank = stitcher.bank
        assert bank is not None and probe.count_subscribers('/pano/cam0/image_raw') == 0
        assert lc_stitcher.transition(Transition.TRANSITION_ACTIVATE) and lc_stitcher.state() == 'active'
        assert graph.wait_for(lambda: probe.count_subscribers('/pano/cam0/image_raw') == 1, 30)
        assert lc_camera.transition(Transition.TRANSITION_CONFIGURE) and lc_camera.state() == 'inactive'
        assert not graph.wait_for(lambda: erps, 1.0)  # configured, not active: nothing published
        assert lc_camera.transition(Transition.TRANSITION_ACTIVATE) and lc_camera.state() == 'active'
        assert graph.wait_for(lambda: len(erps) >= 3, 60)

        assert lc_stitcher.transition(Transition.TRANSITION_DEACTIVATE) and lc_stitcher.state() == 'inactive'
        assert graph.wait_for(lambda: probe.count_subscribers('/pano/cam0/image_raw') == 0, 30)
        count, published = len(erps), camera.published
        assert graph.wait_for(lambda: camera.published >= published + 5, 30)  # images go on ...
        assert len(erps) == count and stitcher.bank is bank  # ... no ERP; the bank is kept
        assert lc_stitcher.transition(Transition.TRANSITION_ACTIVATE)
        assert graph.wait_for(lambda: len(erps) >= count + 3, 60) and stitcher.bank is bank

        assert lc_camera.transition(Transition.TRANSITION_DEACTIVATE)
        published = camera.published
        assert not graph.wait_for(lambda: camera.published > published, 1.0)
        assert lc_camera.transition(Transition.TRANSITION_CLEANUP) and lc_camera.state() == 'unconfigured'
        assert camera.source is None and probe.count_publishers('/pano/cam0/image_raw') == 0
        assert lc_stitcher.transition(Transition.TRANSITION_DEACTIVATE)
        assert lc_stitcher.transition(Transition.TRANSITION_CLEANUP) and lc_stitcher.state() == 'unconfigured'
        assert stitcher.bank is None and stitcher.pipeline is None
        assert graph.wait_for(lambda: probe.count_publishers('/pano/erp') == 0, 30)
        assert lc_stitcher.transition(Transition.TRANSITION_CONFIGURE) and stitcher.bank is not None  # again
        assert lc_stitcher.transition(Transition.TRANSITION_INACTIVE_SHUTDOWN)
        assert lc_stitcher.state() == 'finalized' and stitcher.pipeline is None
        assert lc_camera.transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN) and lc_camera.state() == 'finalized'
    finally:
        graph.close()


def test_shutdown_from_active_stops_and_frees(small):
    graph = Graph()
    try:
        probe = graph.add(Node('manager', context=graph.ctx))
        camera = _camera(graph, small, managed=True, rate_hz=50.0)
        graph.start()
        lifecycle = Lifecycle(graph, probe, 'camera_group')
        assert lifecycle.transition(Transition.TRANSITION_CONFIGURE)
        assert lifecycle.transition(Transition.TRANSITION_ACTIVATE)
        assert graph.wait_for(lambda: camera.published >= 3, 30)
        thread = camera._thread
        assert lifecycle.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN) and lifecycle.state() == 'finalized'
        assert not thread.is_alive() and camera.source is None
        published = camera.published
        assert not graph.wait_for(lambda: camera.published > published, 0.5)
    finally:
        graph.close()


def test_a_failed_configure_is_the_transition_result_not_a_traceback(small, tmp_path, capfd):
    missing = tmp_path / 'missing.yaml'
    graph = Graph()
    try:
        probe = graph.add(Node('manager', context=graph.ctx))
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(
            dict(calib=str(missing), managed=True) | SMALL)))
        graph.start()
        lifecycle = Lifecycle(graph, probe, 'stitcher')
        assert not lifecycle.transition(Transition.TRANSITION_CONFIGURE)
        assert lifecycle.state() == 'unconfigured' and stitcher.pipeline is None
        assert stitcher.transition_error.startswith('configure failed: ') and str(missing) in stitcher.transition_error
        assert '\n' not in stitcher.transition_error
    finally:
        graph.close()
    err = capfd.readouterr().err
    assert 'Traceback' not in err and stitcher.transition_error in err


# ---------------------------------------------------------------- sim time

def test_with_sim_time_nothing_is_stamped_before_the_first_clock(small):
    """camera_group and the stitcher with use_sim_time: no image, group, ERP, coverage or
    diagnostics before the first /clock; after it, everything on the simulated clock."""
    graph = Graph()
    try:
        probe = graph.add(Node('sim', context=graph.ctx))
        got = {'image': [], 'group': [], 'erp': [], 'coverage': [], 'diag': []}
        for key, kind, topic, profile in (
                ('image', Image, '/pano/cam0/image_raw', qos('reliable', 50)),
                ('group', Header, '/pano/group', qos('reliable', 50)),
                ('erp', Image, '/pano/erp', qos('reliable', 50)),
                ('coverage', Image, '/pano/erp/coverage', qos('reliable', 1, transient_local=True)),
                ('diag', DiagnosticArray, '/diagnostics', qos('reliable', 50))):
            probe.create_subscription(kind, topic, got[key].append, profile)
        clock = probe.create_publisher(Clock, '/clock', qos('reliable', 10))
        stitcher = _stitcher(graph, small, use_sim_time=True, diagnostics_period_s=0.2)
        camera = _camera(graph, small, rate_hz=20.0, use_sim_time=True)
        graph.start()
        assert graph.wait_for(lambda: camera.count_publishers('/clock') == stitcher.count_publishers('/clock') == 1, 30)
        assert not graph.wait_for(lambda: any(got.values()), 1.5)  # no /clock yet: nothing stamped
        assert camera.published == 0
        clock.publish(Clock(clock=Time(sec=1000, nanosec=5)))
        assert graph.wait_for(lambda: len(got['erp']) >= 3 and got['coverage'] and got['diag'], 60)
        for key in ('image', 'group', 'erp', 'coverage'):  # on the simulated clock
            assert all(1_000_000_000_005 <= stamp_of(m) < 1_001_000_000_000 for m in got[key]), key
        assert stamp_of(got['image'][0]) == stamp_of(got['group'][0]) == stamp_of(got['erp'][0])
        assert stamp_of(got['diag'][0]) >= 1_000_000_000_005
    finally:
        graph.close()
