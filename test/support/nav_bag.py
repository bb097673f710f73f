"""Small rosbag2 writer for the nav_bridge tests (rosbags 0.11 API)."""
from __future__ import annotations

import numpy as np
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)
_T = TS.types


def header(stamp_ns: int, frame_id: str):
    return _T['std_msgs/msg/Header'](
        stamp=_T['builtin_interfaces/msg/Time'](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id=frame_id)


def image(stamp_ns: int, frame_id: str):
    return _T['sensor_msgs/msg/Image'](header=header(stamp_ns, frame_id), height=1, width=1,
                                       encoding='mono8', is_bigendian=0, step=1,
                                       data=np.zeros(1, np.uint8))


def compressed(stamp_ns: int, frame_id: str):
    return _T['sensor_msgs/msg/CompressedImage'](header=header(stamp_ns, frame_id),
                                                 format='jpeg', data=np.zeros(4, np.uint8))


def imu(stamp_ns: int, w: np.ndarray):
    v3 = _T['geometry_msgs/msg/Vector3']
    return _T['sensor_msgs/msg/Imu'](
        header=header(stamp_ns, 'imu'),
        orientation=_T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9), angular_velocity=v3(x=w[0], y=w[1], z=w[2]),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=v3(x=0.0, y=0.0, z=9.8),
        linear_acceleration_covariance=np.zeros(9))


def write_bag(path: str, messages: list[tuple[str, str, object]]) -> None:
    """messages: (topic, msgtype, msg) written in stamp order (their header stamp)."""
    stamp = lambda m: m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # noqa: E731
    with Writer(path, version=9) as writer:
        conns = {}
        for topic, msgtype, msg in sorted(messages, key=lambda x: stamp(x[2])):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=TS)
            writer.write(conns[topic], stamp(msg), TS.serialize_cdr(msg, msgtype))


def write_group_bag(path: str, stamps_ns: list[int], topics: list[str]) -> None:
    """One mono8 1x1 image per topic and stamp: complete groups at ``stamps_ns``."""
    write_bag(path, [(topic, 'sensor_msgs/msg/Image', image(s, topic))
                     for s in stamps_ns for topic in topics])
