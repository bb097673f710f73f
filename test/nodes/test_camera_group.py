"""camera_group node: one stamp per group on every camera topic, CameraInfo, encodings, sources."""
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

sys.path.insert(0, str(Path(__file__).resolve().parent))
from graph_helpers import Graph, overrides, small_setup, stamp_of  # noqa: E402

from openpano_ros.ros import conversions  # noqa: E402
from openpano_ros.ros.nodes import camera_sources  # noqa: E402
from openpano_ros.ros.nodes.camera_group import PARAMETERS, CameraGroup, fourup  # noqa: E402
from openpano_ros.ros.nodes.common import qos  # noqa: E402

CONFIG = Path(__file__).resolve().parents[2] / 'config' / 'camera_group.yaml'
N_GROUPS = 6


@pytest.fixture(scope='session')
def small(tmp_path_factory):
    return small_setup(tmp_path_factory, N_GROUPS)


def test_config_file_matches_declared_parameters():
    params = yaml.safe_load(CONFIG.read_text())['camera_group']['ros__parameters']
    expected = {k: d for k, (d, _) in PARAMETERS.items() if not (isinstance(d, list) and not d)}
    assert params == expected
    assert params['source'] == 'synthetic' and params['rate_hz'] == 20.0


def _probe(graph, n_cams, compressed=False):
    probe = graph.add(Node('probe', context=graph.ctx))
    got = {'image': {i: [] for i in range(n_cams)}, 'info': {i: [] for i in range(n_cams)},
           'jpeg': {i: [] for i in range(n_cams)}, 'group': []}
    q = qos('reliable', 100)
    for i in range(n_cams):
        probe.create_subscription(Image, f'/pano/cam{i}/image_raw', lambda m, i=i: got['image'][i].append(m), q)
        probe.create_subscription(CameraInfo, f'/pano/cam{i}/camera_info', lambda m, i=i: got['info'][i].append(m), q)
        if compressed:
            probe.create_subscription(CompressedImage, f'/pano/cam{i}/image_raw/compressed',
                                      lambda m, i=i: got['jpeg'][i].append(m), q)
    probe.create_subscription(Header, '/pano/group', lambda m: got['group'].append(m), q)
    return got


def test_synthetic_groups_share_one_stamp_per_group(small):
    graph = Graph()
    try:
        got = _probe(graph, 4, compressed=True)
        node = graph.add(CameraGroup(context=graph.ctx, parameter_overrides=overrides(dict(
            calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=N_GROUPS, rate_hz=50.0,
            max_groups=8, wait_for_subscribers=1, publish_compressed=True, depth=20))))
        graph.start()
        assert graph.wait_for(lambda: len(got['group']) >= 8 and all(len(v) >= 8 for v in got['jpeg'].values()), 15)
        group_stamps = [stamp_of(h) for h in got['group']]
        assert len(group_stamps) == 8 and group_stamps == sorted(set(group_stamps))
        assert all(h.frame_id == 'pano_body' for h in got['group'])
        # 50 Hz pacing: 7 intervals of 20 ms (stamps are the publish clock)
        assert np.median(np.diff(group_stamps)) == pytest.approx(20e6, rel=0.25)
        for i in range(4):
            assert [stamp_of(m) for m in got['image'][i]] == group_stamps
            assert [stamp_of(m) for m in got['info'][i]] == group_stamps
            assert [stamp_of(m) for m in got['jpeg'][i]] == group_stamps
            assert {m.header.frame_id for m in got['image'][i] + got['info'][i]} == {f'pano_cam{i}'}
            first = got['image'][i][0]
            assert (first.width, first.height, first.encoding) == (320, 272, 'rgb8')
            # the published pixels are the cached synthetic images, group k of the loop
            for k, msg in enumerate(got['image'][i]):
                np.testing.assert_array_equal(conversions.msg_to_image(msg), small['images'][k % N_GROUPS][i])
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
            calib=small['calib'], synthetic_cache_dir=small['cache'], synthetic_groups=N_GROUPS, rate_hz=0.0,
            max_groups=2, wait_for_subscribers=1, encoding=encoding, depth=20))))
        graph.start()
        assert graph.wait_for(lambda: len(got['image'][3]) >= 2, 10)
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
    assert source.incomplete == 1
