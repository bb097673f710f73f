"""Streaming image-group reader of bag_io: encodings, compressed fallback, tolerance, bounded
pending slots, corrupt messages and missing topics (small synthetic bags written with rosbags)."""

import cv2
import numpy as np
import pytest
from support import replay_bags as rb

from openpano_ros.ros import bag_groups, bag_io
from openpano_ros.ros.bag_io import ReadCounters, format_stamp

TOPICS = [f'/c{i}/image_raw' for i in range(4)]


def _tiny(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, (8, 12, 3), dtype=np.uint8)


def _read(bag, topics=TOPICS, **kwargs):
    counters = ReadCounters()
    errors = []
    with bag_io.open_bag(bag) as reader:
        conns = bag_io.resolve_camera_connections(reader, topics, bag)
        groups = list(bag_groups.iter_image_groups(reader, topics, conns, counters=counters,
                                               on_error=errors.append, **kwargs))
    return groups, counters, errors


def test_encodings_and_compressed_formats_decode_to_rgb(tmp_path):
    images = [[_tiny(k * 4 + i) for i in range(4)] for k in range(2)]
    stamps = rb.stamps(2)
    records = []
    for k, stamp in enumerate(stamps):
        im = images[k]
        records += [
            (TOPICS[0], rb.IMAGE, stamp, rb.serialize(rb.image_msg(im[0], stamp, 'c0', 'bgr8'), rb.IMAGE)),
            (TOPICS[1], rb.IMAGE, stamp + 1, rb.serialize(rb.image_msg(im[1], stamp, 'c1', 'mono8'), rb.IMAGE)),
            (TOPICS[2], rb.IMAGE, stamp + 2, rb.serialize(rb.image_msg(im[2], stamp, 'c2', 'bayer_rggb8'), rb.IMAGE)),
            # the camchain names /c3/image_raw; the bag only has its /compressed (PNG: lossless)
            (TOPICS[3] + '/compressed', rb.COMPRESSED, stamp + 3,
             rb.serialize(rb.compressed_msg(im[3], stamp, 'c3', 'png'), rb.COMPRESSED)),
        ]
    bag = rb.write_records(tmp_path / 'bag', records, 'sqlite3')
    groups, counters, errors = _read(bag)
    assert not errors and counters.groups == 2 and counters.incomplete == 0
    assert [g.stamp_ns for g in groups] == stamps
    for g, im in zip(groups, images):
        assert all(x.shape == (8, 12, 3) and x.dtype == np.uint8 for x in g.images)
        assert np.array_equal(g.images[0], im[0])
        gray = cv2.cvtColor(im[1], cv2.COLOR_RGB2GRAY)
        assert np.array_equal(g.images[1], np.repeat(gray[..., None], 3, axis=2))
        # demosaicing keeps each pixel's own colour sample (away from the border)
        assert np.array_equal(g.images[2][2:-2:2, 2:-2:2, 0], im[2][2:-2:2, 2:-2:2, 0])
        assert np.array_equal(g.images[2][3:-2:2, 3:-2:2, 2], im[2][3:-2:2, 3:-2:2, 2])
        assert np.array_equal(g.images[3], im[3])


def test_tolerance_groups_separately_stamped_cameras(tmp_path):
    stamps = rb.stamps(5)
    records = []
    for stamp in stamps:
        for i, topic in enumerate(TOPICS):
            s = stamp + i * 2_000_000  # each camera stamped 2 ms later
            records.append((topic, rb.IMAGE, s, rb.serialize(rb.image_msg(_tiny(i), s, f'c{i}'), rb.IMAGE)))
    bag = rb.write_records(tmp_path / 'bag', records)
    exact, counters, _ = _read(bag)
    assert exact == [] and counters.incomplete == 20  # every stamp alone
    groups, counters, _ = _read(bag, tolerance_ns=10_000_000)
    assert [g.stamp_ns for g in groups] == stamps and counters.incomplete == 0
    assert groups[1].stamps_ns == [stamps[1] + i * 2_000_000 for i in range(4)]


def test_incomplete_groups_counted_with_bounded_pending(tmp_path):
    stamps = rb.stamps(12)
    skip = {(k, 3) for k in range(3, 8)} | {(10, 0)}  # camera 3 silent for 5 groups, one lost frame
    records = [(topic, rb.IMAGE, stamp + i, rb.serialize(rb.image_msg(_tiny(i), stamp, f'c{i}'), rb.IMAGE))
               for k, stamp in enumerate(stamps) for i, topic in enumerate(TOPICS) if (k, i) not in skip]
    bag = rb.write_records(tmp_path / 'bag', records)
    groups, counters, _ = _read(bag, max_pending=2)
    expected = [s for k, s in enumerate(stamps) if k not in range(3, 8) and k != 10]
    assert [g.stamp_ns for g in groups] == expected
    assert counters.incomplete == 6 and counters.groups == 6
    # the stamp reader of `openpano associate` agrees
    assert bag_io.read_group_stamps(bag, TOPICS).stamps_ns == expected


def test_corrupt_messages_are_named_and_skipped(tmp_path):
    stamps = rb.stamps(6)
    good = lambda k, i: rb.serialize(rb.image_msg(_tiny(i), stamps[k], f'c{i}'), rb.IMAGE)  # noqa: E731
    replace = {(1, 2): good(1, 2)[:60],  # truncated serialization
               (3, 1): rb.serialize(rb.image_msg(_tiny(1), stamps[3], 'c1'), rb.IMAGE)}
    short = rb.image_msg(_tiny(1), stamps[3], 'c1')
    short.data = short.data[:100]  # pixel data shorter than height * step
    replace[(3, 1)] = rb.serialize(short, rb.IMAGE)
    records = [(topic, rb.IMAGE, stamps[k] + i, replace.get((k, i)) or good(k, i))
               for k in range(6) for i, topic in enumerate(TOPICS)]
    bag = rb.write_records(tmp_path / 'bag', records)
    groups, counters, errors = _read(bag)
    assert [g.stamp_ns for g in groups] == [stamps[k] for k in (0, 2, 4, 5)]
    assert counters.errors == 2 and counters.skipped == 2 and counters.incomplete == 0
    assert str(errors[0]).startswith(f'{TOPICS[2]} at stamp {format_stamp(stamps[1])}: corrupt')
    assert str(errors[1]).startswith(f'{TOPICS[1]} at stamp {format_stamp(stamps[3])}: ')
    assert 'bytes of data' in str(errors[1])
    assert counters.errors_by_topic == {TOPICS[2]: 1, TOPICS[1]: 1}


def test_missing_topic_names_it_and_lists_the_image_topics(tmp_path):
    stamp = rb.STAMP0
    records = [(t, rb.IMAGE, stamp, rb.serialize(rb.image_msg(_tiny(0), stamp), rb.IMAGE)) for t in TOPICS[:3]]
    bag = rb.write_records(tmp_path / 'bag', records)
    with bag_io.open_bag(bag) as reader, pytest.raises(ValueError) as err:
        bag_io.resolve_camera_connections(reader, TOPICS, bag)
    assert f'camera topic {TOPICS[3]} (cam3) not found' in str(err.value)
    assert TOPICS[0] in str(err.value)


def test_ros1_bag(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC)
    t = ts.types
    stamps = rb.stamps(3)
    path = tmp_path / 'field.bag'
    with Writer(path) as writer:
        conns = [writer.add_connection(topic, 'sensor_msgs/msg/Image', typestore=ts) for topic in TOPICS]
        for k, stamp in enumerate(stamps):
            for i, conn in enumerate(conns):
                image = _tiny(i)
                msg = t['sensor_msgs/msg/Image'](
                    header=t['std_msgs/msg/Header'](seq=k, stamp=t['builtin_interfaces/msg/Time'](
                        sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=f'c{i}'),
                    height=8, width=12, encoding='rgb8', is_bigendian=0, step=36, data=image.reshape(-1))
                raw = ts.serialize_ros1(msg, 'sensor_msgs/msg/Image')
                writer.write(conn, stamp + i, raw if (k, i) != (1, 0) else raw[:40])
    assert bag_io.is_bag(path)
    groups, counters, errors = _read(path)
    assert [g.stamp_ns for g in groups] == [stamps[0], stamps[2]]
    assert np.array_equal(groups[0].images[2], _tiny(2))
    assert len(errors) == 1 and str(errors[0]).startswith(f'{TOPICS[0]} at stamp {format_stamp(stamps[1])}')
