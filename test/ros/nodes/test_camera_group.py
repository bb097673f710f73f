"""camera_group node: one stamp per group on every camera topic, CameraInfo, encodings, sources; the
topic rule it shares with the stitcher (camchain rostopic entries), the stitcher's report of missing
input and its /tf_static."""
import importlib.util
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header
from support.graph import Graph, overrides, stamp_of
from support.paths import CONFIG
from support.replay_bags import write_records

from openpano_ros.core.geometry.frames import rig_frames
from openpano_ros.core.geometry.rig import load_camchain
from openpano_ros.core.navigation.rig_poses import Mounting
from openpano_ros.ros import cdr, conversions
from openpano_ros.ros.nodes import camera_sources
from openpano_ros.ros.nodes import stitcher as stitcher_module
from openpano_ros.ros.nodes.camera_group import PARAMETERS, CameraGroup, fourup
from openpano_ros.ros.nodes.common import qos
from openpano_ros.ros.nodes.stitcher import Stitcher, transform_msgs
from openpano_ros.ros.topics import camera_info_topic, camera_topics, root_name, waiting_for_images

CAMERA_GROUP_YAML = CONFIG / 'camera_group.yaml'


def test_config_file_matches_declared_parameters():
    params = yaml.safe_load(CAMERA_GROUP_YAML.read_text())['/**/camera_group']['ros__parameters']
    expected = {s.name: s.default for s in PARAMETERS if s.default != []}
    assert params == expected
    for setting in PARAMETERS:
        assert setting.check(params.get(setting.name, setting.default), str(CAMERA_GROUP_YAML)) == setting.default
    assert params['source'] == 'synthetic' and params['rate_hz'] == 20.0


def _probe(graph, n_cams, compressed=False):
    probe = graph.add(Node('probe', context=graph.ctx))
    got = {'image': {i: [] for i in range(n_cams)}, 'info': {i: [] for i in range(n_cams)},
           'jpeg': {i: [] for i in range(n_cams)}, 'group': [], 'pose': []}
    q = qos('reliable', 100)
    for i in range(n_cams):
        probe.create_subscription(Image, f'/pano/cam{i}/image_raw', lambda m, i=i: got['image'][i].append(m), q)
        probe.create_subscription(CameraInfo, f'/pano/cam{i}/camera_info', lambda m, i=i: got['info'][i].append(m), q)
        if compressed:
            probe.create_subscription(CompressedImage, f'/pano/cam{i}/image_raw/compressed',
                                      lambda m, i=i: got['jpeg'][i].append(m), q)
    probe.create_subscription(Header, '/pano/group', lambda m: got['group'].append(m), q)
    probe.create_subscription(PoseStamped, '/test/nav/pose', lambda m: got['pose'].append(m), q)
    return got


def test_synthetic_groups_share_one_stamp_per_group(small):
    graph = Graph()
    try:
        got = _probe(graph, 4, compressed=True)
        node = graph.add(CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=small['n_groups'], rate_hz=50.0,
            max_groups=8, wait_for_subscribers=1, publish_compressed=True, depth=20, pose_topic='/test/nav/pose'))))
        graph.start()
        assert graph.wait_for(lambda: len(got['group']) >= 8 and all(len(v) >= 8 for v in got['jpeg'].values())
                              and len(got['pose']) >= 8, 30)
        group_stamps = [stamp_of(h) for h in got['group']]
        # the synthetic rig's true pose per group, as the FLU body's in 'map' (nav_bridge's convention)
        assert [stamp_of(m) for m in got['pose']] == group_stamps
        for k, msg in enumerate(got['pose']):
            o, q = msg.pose.position, msg.pose.orientation
            pose = Mounting().rig_pose(np.array([q.x, q.y, q.z, q.w]), np.array([o.x, o.y, o.z]))
            truth = small['poses'][k % small['n_groups']]
            assert msg.header.frame_id == 'map' and pose.motion_from(truth)[0] < 1e-6
            assert np.allclose(pose.p_world_body, truth.p_world_body)
        assert got['pose'][1].pose.position != got['pose'][0].pose.position  # the rig moves
        assert len(group_stamps) == 8 and group_stamps == sorted(set(group_stamps))
        assert all(h.frame_id == 'pano_body' for h in got['group'])
        # 50 Hz pacing (stamps are the publish clock): group k is never published before k periods, so
        # 7 intervals span at least 140 ms (a loaded machine only makes them longer)
        assert group_stamps[-1] - group_stamps[0] >= 7 * 20e6 * 0.95
        for i in range(4):
            assert [stamp_of(m) for m in got['image'][i]] == group_stamps
            assert [stamp_of(m) for m in got['info'][i]] == group_stamps
            assert [stamp_of(m) for m in got['jpeg'][i]] == group_stamps
            assert {m.header.frame_id for m in got['image'][i] + got['info'][i]} == {f'pano_cam{i}'}
            first = got['image'][i][0]
            assert (first.width, first.height, first.encoding) == (320, 272, 'rgb8')
            # the published pixels are the cached synthetic images, group k of the loop
            for k, msg in enumerate(got['image'][i]):
                np.testing.assert_array_equal(conversions.msg_to_image(msg), small['images'][k % small['n_groups']][i])
            info = got['info'][i][0]
            assert info.distortion_model == 'equidistant' and len(info.d) == 4
            assert info.k[0] == pytest.approx(75.0) and (info.width, info.height) == (320, 272)
        jpeg = conversions.compressed_msg_to_image(got['jpeg'][1][0])
        assert np.abs(jpeg.astype(int) - small['images'][0][1]).mean() < 6
        assert node.done.is_set() and node.published == 8
    finally:
        graph.close()


@pytest.mark.parametrize('encoding', ['bgr8', 'mono8', 'bayer_rggb8'])
def test_published_encodings_decode_back(small, encoding):
    graph = Graph()
    try:
        got = _probe(graph, 4)
        graph.add(CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=small['n_groups'], rate_hz=0.0,
            max_groups=2, wait_for_subscribers=1, encoding=encoding, depth=20))))
        graph.start()
        assert graph.wait_for(lambda: len(got['image'][3]) >= 2, 30)
        msg = got['image'][3][0]
        assert msg.encoding == encoding
        image = conversions.msg_to_image(msg)
        truth = small['images'][0][3]
        if encoding == 'mono8':
            np.testing.assert_array_equal(image, cv2.cvtColor(truth, cv2.COLOR_RGB2GRAY))
        elif encoding == 'bgr8':
            np.testing.assert_array_equal(image, truth)
        else:  # demosaicked: close to the truth away from edges
            assert np.abs(image.astype(int) - truth).mean() < 12
    finally:
        graph.close()


@pytest.mark.parametrize('wait_s', [0.5, 3.0])
def test_publishing_starts_after_the_subscriber_wait_when_too_few_subscribe(small, wait_s):
    """Two subscribers wanted, only the probe subscribes: the groups come after `wait_for_subscribers_s`."""
    graph = Graph()
    try:
        got = _probe(graph, 4)
        started = time.monotonic()
        graph.add(CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=small['n_groups'], rate_hz=0.0,
            max_groups=1, wait_for_subscribers=2, wait_for_subscribers_s=wait_s, depth=20))))
        graph.start()
        assert graph.wait_for(lambda: len(got['group']) >= 1, wait_s + 30)
        assert wait_s <= time.monotonic() - started < wait_s + 6  # not the default 10 s
    finally:
        graph.close()


def test_fourup_layouts():
    images = [np.full((2, 3, 3), k, np.uint8) for k in range(4)]
    one_row = fourup(images, '1x4')
    assert one_row.shape == (2, 12, 3) and one_row[0, ::3, 0].tolist() == [0, 1, 2, 3]
    grid = fourup(images, '2x2')
    assert grid.shape == (4, 6, 3) and [grid[0, 0, 0], grid[0, 3, 0], grid[2, 0, 0], grid[2, 3, 0]] == [0, 1, 2, 3]
    with pytest.raises(ValueError):
        fourup(images, '3x1')


def test_folder_source_groups_file_sets(tmp_path):
    for key in ('0002', '0001', '0003'):
        for i in range(4):
            if key == '0003' and i == 2:
                continue  # incomplete set
            cv2.imwrite(str(tmp_path / f'{key}_cam{i}.png'), np.full((4, 5, 3), int(key) * 10 + i, np.uint8))
    source = camera_sources.FolderSource(tmp_path, 4, loop=False)
    groups = list(source)
    assert len(groups) == 2
    assert [g.images[2][0, 0, 0] for g in groups] == [12, 22]
    assert all(g.stamp_ns is None for g in groups)
    subdirs = tmp_path / 'sub'
    for i in range(2):
        (subdirs / f'cam{i}').mkdir(parents=True)
        cv2.imwrite(str(subdirs / f'cam{i}' / '1700000000000000000.png'), np.zeros((4, 5), np.uint8))
    (group,) = camera_sources.FolderSource(subdirs, 2, loop=False)
    assert group.stamp_ns == 1_700_000_000_000_000_000 and group.images[0].shape == (4, 5)
    with pytest.raises(ValueError, match='no complete set'):
        camera_sources.FolderSource(tmp_path / 'sub' / 'cam0', 4)


def test_trigger_grouper_groups_by_capture_time_and_drops_outliers():
    grouper = camera_sources.TriggerGrouper(3, max_spread_s=0.005)
    out = []
    ms = 1_000_000
    # trigger 1 complete; trigger 2 loses device 1's frame; trigger 3 complete
    for dev, t in [(0, 100), (1, 101), (2, 102), (0, 150), (2, 151), (0, 200), (1, 201), (2, 203)]:
        out += grouper.add(dev, t * ms, f'{dev}@{t}')
    assert [g.stamp_ns for g in out] == [100 * ms, 200 * ms]
    assert out[1].images == ['0@200', '1@201', '2@203']
    assert grouper.dropped_groups == 2 and grouper.dropped_frames == 2  # 0@150 and 2@151


def test_bag_source_groups_by_stamp(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    Img, Hdr, Time = (store.types[k] for k in ('sensor_msgs/msg/Image', 'std_msgs/msg/Header',
                                                'builtin_interfaces/msg/Time'))
    bag = tmp_path / 'bag'
    topics = [f'/cam{i}/image' for i in range(2)]
    with Writer(bag, version=9) as writer:
        conns = [writer.add_connection(t, Img.__msgtype__, typestore=store) for t in topics]
        t = 0
        for k, stamp in enumerate([10, 20, 30]):
            for i, conn in enumerate(conns):
                if stamp == 20 and i == 1:
                    continue
                pixels = np.full((2, 3, 3), k * 10 + i, np.uint8)[..., ::-1].copy()  # bgr8
                msg = Img(header=Hdr(stamp=Time(sec=0, nanosec=stamp), frame_id='c'), height=2, width=3,
                          encoding='bgr8', is_bigendian=0, step=9, data=pixels.reshape(-1))
                t += 1
                writer.write(conn, t, store.serialize_cdr(msg, Img.__msgtype__))
    source = camera_sources.BagSource(bag, topics)
    groups = list(source)
    assert [g.stamp_ns for g in groups] == [10, 30]
    assert [g.images[1][0, 0].tolist() for g in groups] == [[1, 1, 1], [21, 21, 21]]
    assert source.incomplete == 1 and all(g.pose is None for g in groups)


def test_bag_source_gives_the_groups_the_poses_the_bag_records(tmp_path):
    """A bag recorded beside nav_bridge: camera_group republishes its /pano/nav/pose with the groups."""
    topics = [f'/cam{i}/image' for i in range(2)]
    stamps = [1_000_000_000 + k * 50_000_000 for k in range(3)]
    image = np.zeros((2, 3, 3), np.uint8)
    records = [(t, 'sensor_msgs/msg/Image', s + i, cdr.serialize_image(image, s, 'c'))
               for s in stamps for i, t in enumerate(topics)]
    records += [('/pano/nav/pose', 'geometry_msgs/msg/PoseStamped', s + 10,
                 cdr.serialize_pose_stamped(s, 'map', [k, 2.0 * k, 1.0], [0, 0, 0, 1]))
                for k, s in enumerate(stamps) if k != 1]
    records.append(('/pano/nav/pose', 'geometry_msgs/msg/PoseStamped', stamps[1] + 10,
                    cdr.serialize_pose_stamped(stamps[1], 'map', [float('nan')] * 3, [0, 0, 0, 1])))
    bag = write_records(tmp_path / 'bag', records)
    source = camera_sources.BagSource(bag, topics, pose_topic='/pano/nav/pose')
    groups = list(source)
    assert source.poses_rejected == 1
    for k, group in enumerate(groups):  # group 1: between its neighbours' poses
        _, position = Mounting().flu_pose(group.pose)
        assert np.allclose(position, [k, 2.0 * k, 1.0])


# ---------------------------------------------------------------- one topic rule, camera_group -> stitcher

RIG_TOPICS = ['/rig/front_left/image', '/rig/front_right/image', 'rear_right/image', '/rig/rear_left/image']
RESOLVED_TOPICS = [root_name(t) for t in RIG_TOPICS]  # by a node in the root namespace
SMALL_ERP = dict(erp_width=320, erp_height=160)


def _camchain_with_topics(small, folder: Path, topics) -> Path:
    data = yaml.safe_load(Path(small['calib']).read_text())
    for i, topic in enumerate(topics):
        data[f'cam{i}']['rostopic'] = topic
        if not topic:  # no rostopic: the prefix rule
            del data[f'cam{i}']['rostopic']
    path = folder / 'camchain_topics.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_camera_topics_rule(small, tmp_path):
    rig = load_camchain(_camchain_with_topics(small, tmp_path, RIG_TOPICS))
    assert camera_topics(rig, in_root=False) == RIG_TOPICS
    assert camera_topics(rig) == RESOLVED_TOPICS == ['/rig/front_left/image', '/rig/front_right/image',
                                                     '/rear_right/image', '/rig/rear_left/image']
    assert camera_topics(rig, ['/a', '/b', '/c', '/d']) == ['/a', '/b', '/c', '/d']
    plain = load_camchain(_camchain_with_topics(small, tmp_path, ['', '/x/image', '', '']))
    assert camera_topics(plain, prefix='/drone/') == ['/drone/cam0/image_raw', '/x/image', '/drone/cam2/image_raw',
                                                      '/drone/cam3/image_raw']
    assert camera_topics(plain, in_root=False) == ['pano/cam0/image_raw', '/x/image', 'pano/cam2/image_raw',
                                                   'pano/cam3/image_raw']
    with pytest.raises(ValueError, match='3 image topics'):
        camera_topics(rig, ['/a', '/b', '/c'])
    with pytest.raises(ValueError, match=r"several cameras on the image topic\(s\) \['/a'\]"):
        camera_topics(rig, ['/a', '/b', '/a', '/d'])
    assert [camera_info_topic(t) for t in ['/rig/front_left/image', 'rear/image_raw', '/image', 'image']] == \
        ['/rig/front_left/camera_info', 'rear/camera_info', '/camera_info', 'camera_info']


def test_waiting_for_images_names_wanted_and_published_topics():
    text = waiting_for_images(['/rig/cam0/image'], [('/pano/cam0/image_raw', 'sensor_msgs/msg/Image', 1),
                                                     ('/rig/cam0/image', 'sensor_msgs/msg/Image', 0),
                                                     ('/pano/c/compressed', 'sensor_msgs/msg/CompressedImage', 2),
                                                     ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', 3)], 5)
    assert text.startswith('no image for 5 s on any of /rig/cam0/image; image topics with publishers: ')
    assert '/pano/c/compressed (CompressedImage, 2 publishers), /pano/cam0/image_raw (Image, 1 publisher)' in text
    assert '/diagnostics' not in text and text.count('/rig/cam0/image') == 1
    assert 'publishers: none' in waiting_for_images(['/a'], [], 5)


def _folder_source(small, folder: Path) -> Path:
    folder.mkdir()
    for k, images in enumerate(small['images'][:3]):
        for i, image in enumerate(images):
            cv2.imwrite(str(folder / f'{k:04d}_cam{i}.png'), image[..., ::-1])
    return folder


def test_camera_group_and_stitcher_connect_through_camchain_rostopics(small, tmp_path):
    calib = str(_camchain_with_topics(small, tmp_path, RIG_TOPICS))
    folder = _folder_source(small, tmp_path / 'images')
    graph = Graph()
    try:
        probe = graph.add(Node('probe', context=graph.ctx))
        got = {'erp': [], 'info': [], 'image': []}
        q = qos('reliable', 50)
        probe.create_subscription(Image, '/pano/erp', got['erp'].append, q)
        probe.create_subscription(CameraInfo, '/rig/front_left/camera_info', got['info'].append, q)
        for topic in RESOLVED_TOPICS:  # camera_group waits for the stitcher and the probe on every camera topic
            probe.create_subscription(Image, topic, got['image'].append if topic == '/rear_right/image' else id, q)
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=calib, method='fixed_feather', input_reliability='reliable', input_depth=20, queue_size=20)
            | SMALL_ERP)))
        camera = graph.add(CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=calib, source='folder', folder=str(folder), rate_hz=10.0, max_groups=6, wait_for_subscribers=2,
            depth=20))))
        assert camera.image_topics == RESOLVED_TOPICS
        assert stitcher.input_topics == RESOLVED_TOPICS
        graph.start()
        assert graph.wait_for(lambda: len(got['erp']) >= 6 and len(got['info']) >= 6, 30)
        assert probe.count_publishers('/pano/cam0/image_raw') == 0
        group_stamps = [stamp_of(m) for m in got['image']]
        assert [stamp_of(m) for m in got['erp']] == group_stamps == [stamp_of(m) for m in got['info']]
        erp = conversions.msg_to_image(got['erp'][0])
        assert erp.shape == (160, 320, 3) and np.mean(erp.max(axis=-1) > 0) > 0.95  # rendered from all four
        assert got['info'][0].header.frame_id == 'pano_cam0' and got['info'][0].width == 320
        assert stitcher._report_missing_input() is None  # images arrived: nothing to report
    finally:
        graph.close()


def test_stitcher_reports_once_what_it_waits_for(small, tmp_path, monkeypatch):
    monkeypatch.setattr(stitcher_module, 'INPUT_WAIT_S', 0.5)
    calib = str(_camchain_with_topics(small, tmp_path, RIG_TOPICS))
    graph = Graph()
    try:
        other = graph.add(Node('other_camera', context=graph.ctx))
        other.create_publisher(Image, '/pano/cam0/image_raw', qos('reliable', 1))
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=calib, method='fixed_feather') | SMALL_ERP)))
        warnings = []
        logger = stitcher.get_logger()
        original = logger.warning
        logger.warning = lambda text, *a, **k: (warnings.append(text), original(text, *a, **k))[1]
        graph.start()
        reports = lambda: [w for w in warnings if w.startswith('no image for')]  # noqa: E731
        assert graph.wait_for(lambda: reports(), 30)
        assert not graph.wait_for(lambda: len(reports()) > 1, 1.5)  # once, not every poll
        text = reports()[0]
        assert 'on any of /rig/front_left/image, /rig/front_right/image, /rear_right/image, /rig/rear_left/image;' \
            in text
        assert '/pano/cam0/image_raw (Image, 1 publisher)' in text
    finally:
        graph.close()


# ---------------------------------------------------------------- TF

def test_transform_msgs_carry_the_rig_frames(small):
    rig = small['rig']
    frames = rig_frames(rig)
    msgs = transform_msgs(frames, stamp=stitcher_module.TransformStamped().header.stamp)
    assert [(m.header.frame_id, m.child_frame_id) for m in msgs] == [('pano_body', f'pano_cam{i}') for i in range(4)]
    for msg, cam in zip(msgs, rig.cameras):
        t, q = msg.transform.translation, msg.transform.rotation
        np.testing.assert_allclose([t.x, t.y, t.z], cam.center_body, atol=1e-12)
        x, y, z, w = q.x, q.y, q.z, q.w
        # the optical axis (camera z) rotated by the quaternion is the camera's axis in the body frame
        axis = [2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)]
        np.testing.assert_allclose(axis, cam.axis_body, atol=1e-12)


@pytest.mark.skipif(importlib.util.find_spec('tf2_msgs') is None,
                    reason='tf2_msgs is not installed (it comes with ROS 2, not with the PyPI wheels): TF is off')
def test_stitcher_publishes_tf_static(small):
    from tf2_msgs.msg import TFMessage
    graph = Graph()
    try:
        probe = graph.add(Node('probe', context=graph.ctx))
        got = []
        stitcher = graph.add(Stitcher(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], method='fixed_feather', sectors=3, sector_size=[64, 48]) | SMALL_ERP)))
        graph.start()
        # a late subscriber still gets the static frames (transient-local)
        probe.create_subscription(TFMessage, '/tf_static', got.append, qos('reliable', 1, transient_local=True))
        assert graph.wait_for(lambda: got, 30)
        transforms = got[0].transforms
        assert [m.child_frame_id for m in transforms] == [f'pano_cam{i}' for i in range(4)] + \
            [f'pano_sector{k}' for k in range(3)]
        expected = rig_frames(stitcher.rig, sector_views=stitcher.sectors.views)
        for msg, frame in zip(transforms, expected):
            t, q = msg.transform.translation, msg.transform.rotation
            np.testing.assert_allclose([t.x, t.y, t.z], frame.translation, atol=1e-12)
            np.testing.assert_allclose([q.x, q.y, q.z, q.w], frame.quaternion_xyzw, atol=1e-12)
    finally:
        graph.close()


def test_diagnostics_name_the_node_and_warn_on_late_ticks(small):
    """diagnostic_updater conventions: '<node>: <task>', hardware_id from the camchain, WARN while
    the source cannot keep the rate (late ticks), OK while it can."""
    from diagnostic_msgs.msg import DiagnosticArray

    def run(rate_hz):
        graph = Graph()
        statuses = []
        try:
            probe = graph.add(Node('diag_probe', context=graph.ctx))
            probe.create_subscription(DiagnosticArray, '/diagnostics', lambda m: statuses.extend(m.status),
                                      qos('reliable', 100))
            graph.add(CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
                calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=small['n_groups'],
                rate_hz=rate_hz, loop=True))))
            graph.start()
            assert graph.wait_for(lambda: len(statuses) >= 3, 30)
            return statuses
        finally:
            graph.close()

    fast = run(10000.0)  # a tick every 0.1 ms, the maximum: the source is late all the time (at 2 kHz a fast
    # machine published small groups on time now and then)
    assert all(s.name == '/camera_group: camera groups' for s in fast)
    assert fast[-1].hardware_id == Path(small['calib']).name
    assert fast[-1].level == b'\x01' and 'late ticks' in fast[-1].message
    slow = run(5.0)
    assert slow[-1].level == b'\x00'
