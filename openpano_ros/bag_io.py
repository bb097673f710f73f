"""Image-group stamps and gyro streams from ROS bags (ROS-free, rosbags ``AnyReader``).

A group is the set of camera images sharing one identical header stamp; a stamp missing on some
camera topic is an incomplete group, counted and left out. Camera topics come from a Kalibr
camchain (``camN.rostopic``) or default to every image topic in the bag.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
IMU_TYPE = 'sensor_msgs/msg/Imu'


@dataclass(frozen=True)
class GroupStamps:
    """Sorted stamps (ns) of complete groups, the camera topics used, incomplete-group count."""

    stamps_ns: list[int]
    topics: list[str]
    incomplete: int


def camchain_topics(path: str | Path) -> list[str]:
    """``rostopic`` of cam0, cam1, ... in a Kalibr camchain YAML."""
    with open(path, encoding='utf-8') as f:
        chain = yaml.safe_load(f) or {}
    cams = sorted((k for k in chain if k.startswith('cam') and k[3:].isdigit()),
                  key=lambda k: int(k[3:]))
    topics = [chain[k].get('rostopic') for k in cams]
    if not topics or not all(topics):
        raise ValueError(f'camchain {path}: every camN needs a rostopic')
    return topics


def _open(bag: str | Path) -> AnyReader:
    if not Path(bag).exists():
        raise FileNotFoundError(f'bag not found: {bag}')
    return AnyReader([Path(bag)], default_typestore=get_typestore(Stores.ROS2_JAZZY))


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def read_group_stamps(bag: str | Path, topics: list[str] | None = None) -> GroupStamps:
    """Group stamps of ``topics`` (default: every Image / CompressedImage topic)."""
    with _open(bag) as reader:
        images = [c for c in reader.connections if c.msgtype in IMAGE_TYPES]
        wanted = sorted({c.topic for c in images}) if topics is None else list(topics)
        missing = sorted(set(wanted) - {c.topic for c in images})
        if not wanted:
            raise ValueError(f'bag {bag} has no sensor_msgs Image/CompressedImage topic')
        if missing:
            raise ValueError(f'bag {bag} lacks the camera image topics {missing}')
        seen: dict[int, set[str]] = defaultdict(set)
        for conn, _, raw in reader.messages([c for c in images if c.topic in wanted]):
            seen[_stamp_ns(reader.deserialize(raw, conn.msgtype))].add(conn.topic)
    complete = sorted(s for s, got in seen.items() if len(got) == len(wanted))
    return GroupStamps(complete, wanted, len(seen) - len(complete))


def read_imu(bag: str | Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps (s) and angular velocity (N, 3) rad/s of a sensor_msgs/Imu topic."""
    with _open(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic and c.msgtype == IMU_TYPE]
        if not conns:
            raise ValueError(f'bag {bag}: no sensor_msgs/msg/Imu topic {topic}')
        t, w = [], []
        for conn, _, raw in reader.messages(conns):
            msg = reader.deserialize(raw, conn.msgtype)
            t.append(_stamp_ns(msg) * 1e-9)
            w.append((msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z))
    order = np.argsort(t, kind='stable')
    return np.array(t)[order], np.array(w, float).reshape(-1, 3)[order]
