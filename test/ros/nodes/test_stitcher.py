"""stitcher node over real rclpy/DDS: ERPs with the group stamps, 4-up and compressed inputs,
a silenced camera (degraded output, diagnostics, recovery), bad input, runtime method change, a bad calibration
at start-up."""
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image
from support.graph import Graph, black, diag_values, overrides, stamp_of
from support.paths import CONFIG
from support.stitcher_feed import (
    GRID,
    SMALL_ERP,
    STITCHER_READY_S,
    WAITED_JOBS,
    FakeCameras,
    fed_stitcher,
    probe_outputs,
    wait_diag,
)

from openpano_ros.core.formation.methods import METHODS, make_formation
from openpano_ros.core.formation.methods.routing import DegradedRenderer, RoutingFormation
from openpano_ros.core.geometry.projection_bank import RADIUS_BANK_M, ProjectionBank
from openpano_ros.core.pipeline.group import Group
from openpano_ros.core.pipeline.scheduler import ScheduledStitcher
from openpano_ros.core.pipeline.settings import DEFAULT_METHOD, defaults, read_params_file
from openpano_ros.paths import dead_shm_segments
from openpano_ros.ros import conversions
from openpano_ros.ros.nodes import managed as managed_module
from openpano_ros.ros.nodes import stitcher as stitcher_module
from openpano_ros.ros.nodes.camera_group import CameraGroup
from openpano_ros.ros.nodes.common import qos
from openpano_ros.ros.nodes.stitcher import Stitcher, split_fourup

STITCHER_YAML = CONFIG / 'stitcher.yaml'


@pytest.fixture(scope='session')
def small_bank(small):
    return ProjectionBank(small['rig'], GRID, RADIUS_BANK_M)


def test_config_file_matches_declared_parameters():
    params = read_params_file(STITCHER_YAML)
    # every setting at the table's default; rcl cannot read an empty list, so those are comments
    assert params == {k: v for k, v in defaults().items() if v != []}
    assert '# image_topics: []' in STITCHER_YAML.read_text()
    assert (params['queue_size'], params['radius_every'], params['exposure_every']) == (2, 5, 10)
    assert (params['erp_width'], params['erp_height']) == (1280, 640)


UNPACED = dict(queue_size=100, input_reliability='reliable', input_depth=100, sync_buffer=100, erp_depth=100)


def _run_pipeline(small, camera_params, stitcher_params, n_groups=12):
    graph = Graph()
    try:
        _, got = probe_outputs(graph)
        # camera_group first: it renders/loads before any thread of this test runs
        camera = graph.add(CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=small['n_groups'],
            rate_hz=0.0, max_groups=n_groups, wait_for_subscribers=1, wait_for_subscribers_s=STITCHER_READY_S,
            depth=100) | camera_params)))
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(
            dict(calib=small['calib'], method=DEFAULT_METHOD) | SMALL_ERP | UNPACED | stitcher_params)))
        graph.start()
        graph.wait_for(lambda: len(got['erp']) >= n_groups and len(got['group']) >= n_groups, STITCHER_READY_S + 25)
        time.sleep(0.3)  # nothing more may arrive
        got['dropped'] = stitcher.scheduler.counters.dropped
        return got, camera, stitcher
    finally:
        graph.close()


def _offline_first_erp(small, bank, images):
    """Group 0 through the core alone, rendered like the node's first group: with the default
    state while its estimate runs in the background (deterministic)."""
    scheduler = ScheduledStitcher(RoutingFormation(make_formation(DEFAULT_METHOD, bank), bank),
                                  inline_first_estimate=False)
    try:
        return scheduler.process(Group(0, images)).erp
    finally:
        scheduler.close()


def _check_one_erp_per_group(got, small, bank, n_groups=12):
    group_stamps = [stamp_of(h) for h in got['group']]
    erp_stamps = [stamp_of(m) for m in got['erp']]
    assert len(group_stamps) == n_groups
    assert erp_stamps == group_stamps  # one ERP per group, in order, with the group's stamp
    first = got['erp'][0]
    assert (first.width, first.height, first.encoding, first.header.frame_id) == (320, 160, 'rgb8', 'pano_body')
    return conversions.msg_to_image(first)


def test_erp_per_group_with_group_stamps(small, small_bank):
    got, camera, stitcher = _run_pipeline(small, {}, {})
    erp = _check_one_erp_per_group(got, small, small_bank)
    np.testing.assert_array_equal(erp, _offline_first_erp(small, small_bank, small['images'][0]))
    assert got['dropped'] == 0 and stitcher.published == 12


@pytest.mark.parametrize('layout', ['1x4', '2x2'])
def test_fourup_input(small, small_bank, layout):
    got, _, stitcher = _run_pipeline(small, dict(publish_separate=False, fourup_layout=layout),
                                     dict(input_mode='fourup', fourup_layout=layout))
    erp = _check_one_erp_per_group(got, small, small_bank)
    np.testing.assert_array_equal(erp, _offline_first_erp(small, small_bank, small['images'][0]))


def test_compressed_input(small, small_bank):
    got, _, stitcher = _run_pipeline(small, dict(publish_compressed=True, jpeg_quality=95),
                                     dict(compressed_input=True))
    erp = _check_one_erp_per_group(got, small, small_bank)
    truth = _offline_first_erp(small, small_bank, small['images'][0])
    assert np.abs(erp.astype(int) - truth).mean() < 3  # JPEG round trip
    assert stitcher.input_topics[0] == '/pano/cam0/image_raw/compressed'


def test_split_fourup_views():
    image = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    a = split_fourup(np.concatenate([image] * 4, axis=1), '1x4')
    assert all(np.array_equal(v, image) for v in a)
    with pytest.raises(ValueError):
        split_fourup(np.zeros((4, 10, 3), np.uint8), '1x4')


# ---------------------------------------------------------------- failures

def test_silenced_camera_degrades_reports_and_recovers(small, small_bank):
    graph = Graph()
    cams = None
    try:
        _, got = probe_outputs(graph)
        # one exposure estimate only (the first group's), accepted before the camera goes silent: the
        # degraded ERPs are then rendered with the gains read at the end, however slowly a busy machine runs jobs
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], method=DEFAULT_METHOD, camera_timeout_s=0.4, diagnostics_period_s=0.25,
            exposure_every=100000) | WAITED_JOBS | SMALL_ERP)))
        cams = FakeCameras(graph, small)
        graph.start()
        assert graph.wait_for(lambda: stitcher.erp_pub.get_subscription_count() and
                              cams.pubs[3].get_subscription_count(), 30)
        cams.start()
        assert graph.wait_for(lambda: len(got['erp']) >= 10, 30)
        # (a busy machine may drop a group: only the absence decides the level here)
        assert wait_diag(graph, got, lambda d: d['absent_cameras'] == '' and 'absent' not in d['_message'], 30)
        assert wait_diag(graph, got, lambda d: int(d['jobs_accepted_exposure']) >= 1, 60)

        cams.skip = {2}
        assert wait_diag(graph, got, lambda d: d['absent_cameras'] == '2', 30)
        silenced = len(got['erp'])
        assert graph.wait_for(lambda: len(got['erp']) >= silenced + 10, 30)  # output continues
        assert wait_diag(graph, got, lambda d: int(d['degraded_published']) >= 10, 30)
        degraded_diag = diag_values(got['diag'][-1])
        assert degraded_diag['_level'] == 1 and 'cameras 2 absent' in degraded_diag['_message']

        cams.skip = set()
        # (a busy machine may drop a group: only the absence decides the level here)
        assert wait_diag(graph, got, lambda d: d['absent_cameras'] == '' and 'absent' not in d['_message'], 30)
        recovered = len(got['erp'])
        assert graph.wait_for(lambda: len(got['erp']) >= recovered + 5, 30)
        cams.stop()
        time.sleep(0.2)
        gains = stitcher.routing.exposure.gains
    finally:
        if cams is not None:
            cams.stop()
        graph.close()

    index = {stamp: k for stamp, _, k in cams.stamps}
    skipped = {stamp for stamp, skip, _ in cams.stamps if 2 in skip}
    degraded = [m for m in got['erp'] if stamp_of(m) in skipped]
    normal = got['erp'][-5:]
    assert len(degraded) >= 10 and all(stamp_of(m) not in skipped for m in normal)
    renderer = DegradedRenderer(small_bank)
    msg = degraded[-1]
    images = list(small['images'][index[stamp_of(msg)]])
    erp = conversions.msg_to_image(msg)
    # the degraded ERP is the present cameras' renormalized feathering (with the node's gains) ...
    truth = renderer.render(images[:2] + [None] + images[3:], gains)
    assert np.abs(erp.astype(int) - truth).mean() < 1.5
    # ... so where camera 2 dominated, it is not darkened as by a black image fed in (the ratio to the
    # full ERP depends on how far the gains had converged on a busy machine, so it is not asserted)
    black_fed = renderer.render(images[:2] + [np.zeros_like(images[2])] + images[3:], gains)
    dominant = renderer.weights((0, 1, 2, 3))[2] > 0.5
    assert dominant.sum() > 1000
    assert erp[dominant].astype(float).mean() > 1.6 * black_fed[dominant].astype(float).mean()
    assert not black(erp)[small_bank.coverage() > 1].any()


def test_degraded_renderer_renormalizes_over_present_cameras(small, small_bank):
    renderer = DegradedRenderer(small_bank)
    images = [np.full((272, 320, 3), 100 + 40 * i, np.uint8) for i in range(4)]
    erp = renderer.render([images[0], None, images[2], images[3]])
    valid = [small_bank.base(i).valid for i in range(4)]
    only1 = valid[1] & ~(valid[0] | valid[2] | valid[3])
    assert black(erp)[only1].all()
    # where camera 0 alone has weight among the present ones, the ERP is camera 0's flat value
    w = renderer.weights((0, 2, 3))
    alone0 = w[0] > 0.999
    assert alone0.sum() > 100 and np.abs(erp[alone0].astype(int) - 100).max() <= 1
    # weights sum to one wherever a present camera sees: no darkening in the overlaps
    covered = valid[0] | valid[2] | valid[3]
    seen = np.sum(w, axis=0)
    assert np.allclose(seen[covered & (seen > 0)], 1.0)
    assert len(renderer._feathers) == 1
    renderer.render([images[0], None, images[2], images[3]])
    assert len(renderer._feathers) == 1  # cached per set of present cameras


@pytest.mark.parametrize('fault', ['size', 'encoding'])
def test_bad_input_logged_once_skipped_and_counted(small, fault):
    graph = Graph()
    cams = None
    try:
        _, got = probe_outputs(graph)
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], method=DEFAULT_METHOD, diagnostics_period_s=0.25) | SMALL_ERP)))
        errors = []
        logger = stitcher.get_logger()
        original = logger.error
        logger.error = lambda text, *a, **k: (errors.append(text), original(text, *a, **k))[1]
        cams = FakeCameras(graph, small)
        cams.bad = {1: fault}
        graph.start()
        assert graph.wait_for(lambda: cams.pubs[1].get_subscription_count(), 30)
        cams.start()
        assert wait_diag(graph, got, lambda d: int(d['rejected_images'].split(',')[1]) >= 10, 30)
        assert len(got['erp']) == 0  # every group had a bad image: skipped, nothing rendered
        assert wait_diag(graph, got, lambda d: d['_level'] == 2 and d['_message'].endswith(
            'while images arrive: no complete group (no image accepted from cameras 1)'), 30)
        cams.bad = {}
        assert graph.wait_for(lambda: len(got['erp']) >= 5, 30)  # and the node kept running
        assert wait_diag(graph, got, lambda d: int(d['skipped_groups']) >= 10 and d['_level'] == 1
                          and 'input images rejected' in d['_message'], 30)
        cams.stop()
    finally:
        if cams is not None:
            cams.stop()
        graph.close()
    assert len(errors) == 1 and '/pano/cam1/image_raw' in errors[0]
    assert ('calibration resolution' in errors[0]) if fault == 'size' else ('16UC1' in errors[0])


def test_runtime_method_change_is_validated(small):
    with fed_stitcher(small, method='fixed_feather', diagnostics_period_s=0.25) as (graph, stitcher, _, got):
        assert graph.wait_for(lambda: len(got['erp']) >= 3, 30)
        result = stitcher.set_parameters([Parameter('method', value='no_such_method')])[0]
        assert not result.successful and 'fixed_feather' in result.reason
        assert stitcher.get_parameter('method').value == 'fixed_feather'
        result = stitcher.set_parameters([Parameter('erp_width', value=64)])[0]
        assert not result.successful and 'read-only' in result.reason  # restart-only: read_only descriptor
        target = DEFAULT_METHOD if DEFAULT_METHOD != 'fixed_feather' else next(iter(METHODS))
        assert stitcher.set_parameters([Parameter('method', value=target)])[0].successful
        assert wait_diag(graph, got, lambda d: d['method'] == target, 30)
        count = len(got['erp'])
        assert graph.wait_for(lambda: len(got['erp']) >= count + 5, 30)  # renders on with the new method


def test_diagnostics_count_the_depth_updates_per_overlap_jobs_per_kind_and_cpu_cores(small):
    with fed_stitcher(small, method='depth', diagnostics_period_s=0.25) as (graph, stitcher, _, got):
        keys = [f'depth_updates_overlap{o.index}' for o in stitcher.routing.formation.bank.overlaps]
        assert wait_diag(graph, got, lambda d: all(int(d.get(k, 0)) >= 2 for k in keys), 60)
        published = diag_values(got['diag'][-1])
        counted = stitcher.routing.formation.depth_updates
        assert all(int(published[k]) <= counted[o] for k, o in zip(keys, sorted(counted)))  # counts only grow
        # the calibration check passed everywhere on the true camchain
        assert all(published[f'depth_off_calibration_overlap{o}'] == '0' for o in counted), published
        # the two depth jobs (all overlaps each) that made 2 updates each, and the other kinds
        accepted = {kind: int(published[f'jobs_accepted_{kind}']) for kind in ('exposure', 'radius', 'depth')}
        assert accepted['depth'] >= 2 and accepted['exposure'] >= 1 and accepted['radius'] >= 1, accepted
        # CPU cores per diagnostics period: this (test) process's threads, and the job processes' estimates
        cpu = [(float(d['cpu_cores']), float(d['cpu_cores_jobs'])) for d in map(diag_values, got['diag'])]
        assert all(0 < own < os.cpu_count() and 0 <= jobs < os.cpu_count() for own, jobs in cpu), cpu
        assert sum(jobs for _, jobs in cpu) > 0, cpu


def test_jobs_over_their_cpu_budget_wait_and_are_counted(small):
    """job_cpu_cores 0.001: after the first jobs (free: they compile) each job's charge holds the next
    ones back for seconds, while every group renders; the waits are counted in /diagnostics."""
    with fed_stitcher(small, method='ours', radius_every=1, exposure_every=1, job_cpu_cores=0.001,
                       diagnostics_period_s=0.25) as (graph, stitcher, _, got):
        assert wait_diag(graph, got, lambda d: int(d.get('jobs_deferred', 0)) >= 20, 60)
        published = diag_values(got['diag'][-1])
        accepted = sum(int(published[f'jobs_accepted_{kind}']) for kind in ('exposure', 'radius'))
        assert accepted <= 4 < int(published['published']), published  # two free, then one at most each


def _pose(stamp_ns, yaw_rad, x_m):
    msg = PoseStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.pose.position.x = x_m
    msg.pose.orientation.z, msg.pose.orientation.w = np.sin(yaw_rad / 2), np.cos(yaw_rad / 2)
    return msg


def test_navigation_poses_carry_the_depth_and_a_garbage_pose_is_counted_and_logged_once(small):
    """The rig turning 20 deg/s and flying 1 m/s on /pano/nav/pose: the accepted band depth is
    carried to later groups' poses (transport jobs accepted); non-finite or non-unit poses are
    rejected, counted, logged once, and the node renders on."""
    with fed_stitcher(small, method='depth', diagnostics_period_s=0.25) as (graph, stitcher, _, got):
        warnings = []
        logger = stitcher.get_logger()
        original = logger.warning
        logger.warning = lambda text, *a, **k: (warnings.append(text), original(text, *a, **k))[1]
        navigation = graph.add(Node('fake_nav', context=graph.ctx))
        publisher = navigation.create_publisher(PoseStamped, '/pano/nav/pose', qos('reliable', 10))
        start = time.time_ns()

        def publish():
            now = time.time_ns()
            t = (now - start) * 1e-9
            publisher.publish(_pose(now, np.radians(20.0) * t, 1.0 * t))

        navigation.create_timer(0.02, publish)
        keys = [f'depth_transports_overlap{o.index}' for o in stitcher.routing.formation.bank.overlaps]
        assert wait_diag(graph, got, lambda d: all(int(d.get(k, 0)) >= 1 for k in keys), 90)
        bad = _pose(time.time_ns(), 0.0, 0.0)
        bad.pose.orientation.w = 2.0
        for garbage in (bad, _pose(time.time_ns(), float('nan'), 0.0)):
            publisher.publish(garbage)
        assert wait_diag(graph, got, lambda d: int(d['poses_rejected']) == 2, 30)
        count = len(got['erp'])
        assert graph.wait_for(lambda: len(got['erp']) >= count + 5, 30)
        d = diag_values(got['diag'][-1])
        assert int(d['poses_received']) >= 20 and int(d['jobs_accepted_transport']) >= 1
    rejected = [w for w in warnings if 'pose rejected' in w]
    assert len(rejected) == 1 and '/pano/nav/pose' in rejected[0]


def test_sectors_compressed_output_and_latched_coverage(small, small_bank):
    graph = Graph()
    try:
        _, got = probe_outputs(graph)
        sectors = {k: [] for k in range(4)}
        infos = []
        graph.add(CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=small['n_groups'],
            rate_hz=20.0, max_groups=6, wait_for_subscribers=1, wait_for_subscribers_s=STITCHER_READY_S))))
        graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], method=DEFAULT_METHOD, sectors=4, sector_size=[64, 48], sector_fov_deg=100.0,
            publish_compressed=True) | SMALL_ERP)))
        probe = graph.nodes[0]
        for k in range(4):
            probe.create_subscription(Image, f'/pano/sector{k}/image_raw', sectors[k].append, qos('reliable', 50))
        probe.create_subscription(CameraInfo, '/pano/sector1/camera_info', infos.append, qos('reliable', 50))
        graph.start()
        assert graph.wait_for(lambda: len(got['jpeg']) >= 6 and all(len(v) >= 6 for v in sectors.values()),
                              STITCHER_READY_S + 30)
        # a late subscriber still gets the coverage mask (transient-local)
        late = graph.add(Node('late', context=graph.ctx))
        coverage = []
        late.create_subscription(Image, '/pano/erp/coverage', coverage.append,
                                 qos('reliable', 1, transient_local=True))
        assert graph.wait_for(lambda: coverage, 30)
    finally:
        graph.close()
    assert [stamp_of(m) for m in got['jpeg']] == [stamp_of(m) for m in got['erp']]
    assert [stamp_of(m) for m in sectors[2]] == [stamp_of(m) for m in got['erp']]
    view = conversions.msg_to_image(sectors[0][-1])
    assert view.shape == (48, 64, 3) and sectors[3][0].header.frame_id == 'pano_sector3'
    assert infos[0].k[0] == pytest.approx(32 / np.tan(np.radians(50)))
    mask = conversions.msg_to_image(coverage[0])
    np.testing.assert_array_equal(mask, small_bank.coverage())
    assert mask.max() >= 2 and coverage[0].encoding == 'mono8'


def test_startup_objects_are_frozen_when_configured_and_once_more_when_warm(small, monkeypatch):
    events = []  # 'freeze', and the published count after each output
    monkeypatch.setattr(stitcher_module, 'FREEZE_AFTER', 3)
    for module in (stitcher_module, managed_module):
        monkeypatch.setattr(module, 'freeze_startup_objects', lambda: events.append('freeze'))
    publish = stitcher_module.Stitcher._publish
    monkeypatch.setattr(stitcher_module.Stitcher, '_publish', lambda self, out: (publish(self, out),
                                                                                  events.append(self.published)))
    _, _, stitcher = _run_pipeline(small, {}, {})
    assert stitcher.published == 12 and events.count('freeze') == 3
    # camera_group's and the stitcher's configure, then right after the third output
    assert events[:6] == ['freeze', 'freeze', 1, 2, 3, 'freeze']


def test_diagnostics_levels_follow_the_output(small):
    """OK while rendering keeps up; ERROR once input arrives but nothing is output for
    error_no_output_s (a render that hangs); WARN while a slow render makes the queue drop groups;
    the status is named after the node and carries the camchain as hardware_id."""
    with fed_stitcher(small, rate_hz=10.0, method='fixed_feather', diagnostics_period_s=0.2, error_no_output_s=0.6,
                       job_runner='thread') as (graph, stitcher, _, got):
        assert wait_diag(graph, got, lambda d: d['_level'] == 0 and float(d['output_rate_hz']) > 5, 30)
        d = diag_values(got['diag'][-1])
        assert d['_name'] == '/stitcher: ERP output' and got['diag'][-1].status[0].hardware_id == 'camchain_small.yaml'
        formation = stitcher.routing.formation
        release = threading.Event()
        render = formation.render
        formation.render = lambda images: (release.wait(30), render(images))[1]
        assert wait_diag(graph, got, lambda d: d['_level'] == 2 and d['_message'].endswith(
            'while images arrive: rendering stalled (groups complete, none rendered)'), 30)
        release.set()
        formation.render = lambda images: (time.sleep(0.25), render(images))[1]  # 4 Hz against 10 Hz in
        assert wait_diag(graph, got, lambda d: d['_level'] == 1 and 'of groups dropped' in d['_message'], 30)
        formation.render = render
        assert wait_diag(graph, got, lambda d: d['_level'] in (0, 1) and float(d['output_rate_hz']) > 5, 30)


def test_a_node_with_a_bad_calibration_prints_one_line_and_exits_2(tmp_path):
    calib = tmp_path / 'bad.yaml'
    calib.write_text('cam0:\n  camera_model: pinhole\n  intrinsics: [-3, 400, 320, 240]\n')
    env = {**os.environ, 'ROS_DOMAIN_ID': str(1 + (os.getpid() + 7) % 100)}
    dead_before = set(dead_shm_segments(min_age_s=0))
    proc = subprocess.run([sys.executable, '-m', 'openpano_ros.ros.nodes.stitcher', '--ros-args', '-p',
                           f'calib:={calib}'], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith('Stitcher: error: ') and 'bad.yaml' in lines[0], proc.stderr
    assert set(dead_shm_segments(min_age_s=0)) <= dead_before  # its DDS participant was destroyed
