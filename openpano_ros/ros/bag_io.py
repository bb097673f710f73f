"""Image-group stamps and gyro streams from ROS bags (ROS-free, rosbags ``AnyReader``).

A group is the set of camera images sharing one identical header stamp; a stamp missing on some
camera topic is an incomplete group, counted and left out. Camera topics come from a Kalibr
camchain (``camN.rostopic``) or default to every image topic in the bag.
"""
from __future__ import annotations

import struct
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from openpano_ros.core.geometry.rig import camchain_rostopics
from openpano_ros.ros.conversions import stamp_ns

IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
IMU_TYPE = 'sensor_msgs/msg/Imu'


@dataclass(frozen=True)
class GroupStamps:
    """Sorted stamps (ns) of complete groups, the camera topics used, incomplete-group count."""

    stamps_ns: list[int]
    topics: list[str]
    incomplete: int


def camchain_topics(path: str | Path) -> list[str]:
    """``rostopic`` of cam0, cam1, ... in a Kalibr camchain YAML (bounded YAML; errors name file, camera, key)."""
    return camchain_rostopics(path)


def _open(bag: str | Path) -> AnyReader:
    if not Path(bag).exists():
        raise FileNotFoundError(f'bag not found: {bag}')
    return AnyReader([Path(bag)], default_typestore=get_typestore(Stores.ROS2_JAZZY))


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
            seen[stamp_ns(reader.deserialize(raw, conn.msgtype))].add(conn.topic)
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
            t.append(stamp_ns(msg) * 1e-9)
            w.append((msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z))
    order = np.argsort(t, kind='stable')
    return np.array(t)[order], np.array(w, float).reshape(-1, 3)[order]


# ---------------------------------------------------------------- image groups (bag replay)

def format_stamp(stamp_ns: int) -> str:
    """``sec.nanosec`` of a stamp in ns (as ``ros2 topic echo`` shows it)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return f'{sec}.{nsec:09d}'


class BagMessageError(ValueError):
    """A message of the bag that cannot be used; the text names the topic and the stamp."""

    def __init__(self, topic: str, stamp_ns: int | None, reason: str, recorded: bool = False) -> None:
        self.topic, self.stamp_ns, self.reason, self.recorded = topic, stamp_ns, reason, recorded
        if stamp_ns is None:
            where = 'unknown stamp'
        else:
            where = f'{"recorded at" if recorded else "stamp"} {format_stamp(stamp_ns)}'
        super().__init__(f'{topic} at {where}: {reason}')


@dataclass
class BagGroup:
    """One complete image group read from a bag: header stamp of camera 0 and RGB images."""

    stamp_ns: int
    images: list[np.ndarray]
    stamps_ns: list[int]


@dataclass
class ReadCounters:
    """What the group reader saw; `incomplete` includes the slots pending at the end of the bag."""

    messages: int = 0
    groups: int = 0  # complete, decoded groups yielded
    incomplete: int = 0
    skipped: int = 0  # groups left out because one of their messages was unusable
    errors: int = 0
    errors_by_topic: dict[str, int] | None = None

    def as_dict(self) -> dict:
        return {'messages': self.messages, 'groups': self.groups, 'incomplete': self.incomplete,
                'skipped': self.skipped, 'errors': self.errors,
                'errors_by_topic': dict(self.errors_by_topic or {})}


def open_bag(bag: str | Path) -> AnyReader:
    """An (unopened) AnyReader of a rosbag2 folder (sqlite3 / MCAP), an ``.mcap`` or a ROS 1 ``.bag`` file."""
    return _open(bag)


def is_bag(path: str | Path) -> bool:
    """A rosbag2 folder (metadata.yaml), a ROS 1 ``.bag`` or a bare ``.mcap`` file."""
    path = Path(path)
    if path.is_file():
        return path.suffix in ('.bag', '.mcap')
    return path.is_dir() and (path / 'metadata.yaml').is_file()


def find_bags(folder: str | Path) -> list[Path]:
    """The bags directly inside a folder (rosbag2 folders, ``.bag`` and ``.mcap`` files), sorted."""
    return sorted(p for p in Path(folder).iterdir() if is_bag(p))


def resolve_camera_connections(reader: AnyReader, topics: list[str], bag: str | Path = '') -> list[list]:
    """Connections of each camera topic (opened reader). ``<topic>/compressed`` is used when the
    bag lacks ``<topic>`` itself; a missing topic is a ValueError naming it and the bag's image topics."""
    images = [c for c in reader.connections if c.msgtype in IMAGE_TYPES]
    by_topic: dict[str, list] = defaultdict(list)
    for conn in images:
        by_topic[conn.topic].append(conn)
    resolved, missing = [], []
    for i, topic in enumerate(topics):
        conns = by_topic.get(topic) or by_topic.get(f'{topic.rstrip("/")}/compressed')
        if not conns:
            other = [c for c in reader.connections if c.topic == topic]
            missing.append(f'{topic} (cam{i}' + (f', type {other[0].msgtype})' if other else ')'))
        resolved.append(conns or [])
    if missing:
        have = ', '.join(sorted(by_topic)) or 'none'
        raise ValueError(f'bag {bag}: camera topic {" and ".join(missing)} not found '
                         f'(image topics in the bag: {have})')
    return resolved


def _peek_stamp(raw: bytes | memoryview, cdr: bool = True) -> int | None:
    """Header stamp of a serialized message that does not deserialize: CDR and ROS 1 alike keep
    sec, nanosec in bytes 4..12 (after the CDR encapsulation header / after the ROS 1 seq)."""
    head = bytes(raw[:12])
    if len(head) < 12:
        return None
    order = '>' if cdr and head[1] == 0 else '<'  # CDR_BE is 00 00, CDR_LE 00 01
    sec, nsec = struct.unpack(f'{order}iI', head[4:12])
    if sec < 0 or nsec >= 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nsec


def decode_image_msg(msg, msgtype: str) -> np.ndarray:
    """sensor_msgs Image / CompressedImage (rosbags object) -> uint8 RGB (H, W, 3)."""
    import cv2

    from openpano_ros.ros import conversions
    if msgtype.endswith('CompressedImage'):
        image = conversions.decode_compressed(msg.format, msg.data)
    else:
        image = conversions.image_from_fields(msg.encoding, msg.height, msg.width, msg.step, msg.data)
    if image.ndim == 2:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_GRAY2RGB)
    return image


def estimate_groups(reader: AnyReader, connections: list[list]) -> int:
    """Upper bound on the number of groups: the fewest messages of one camera topic."""
    return min(sum(c.msgcount for c in conns) for conns in connections) if connections else 0


def iter_image_groups(reader: AnyReader, topics: list[str], connections: list[list], *,
                      tolerance_ns: int = 0, max_pending: int = 10, on_error=None,
                      check=None, counters: ReadCounters | None = None, stop=None):
    """Yield :class:`BagGroup` in bag order from an opened reader, memory bounded by ``max_pending``.

    Messages are kept serialized-and-parsed (not decoded) until their group is complete; older
    incomplete slots are evicted (counted). ``on_error(BagMessageError)`` is called for a message
    that does not deserialize or decode (its group is skipped); ``check(camera, image, topic)`` may
    raise ValueError for images that do not fit the rig. ``stop()`` -> True ends the reading early.
    """
    from openpano_ros.core.pipeline.group_sync import GroupSynchronizer

    counters = counters if counters is not None else ReadCounters()
    counters.errors_by_topic = counters.errors_by_topic if counters.errors_by_topic is not None else {}
    camera_of = {conn.id: i for i, conns in enumerate(connections) for conn in conns}
    all_conns = [conn for conns in connections for conn in conns]
    sync = GroupSynchronizer(len(topics), max_pending, int(tolerance_ns), camera_timeout_s=0.0)

    def fail(err: BagMessageError, camera: int | None = None) -> None:
        counters.errors += 1
        counters.errors_by_topic[err.topic] = counters.errors_by_topic.get(err.topic, 0) + 1
        if camera is not None and err.stamp_ns is not None and not err.recorded:
            sync.reject(camera, err.stamp_ns)
        if on_error is not None:
            on_error(err)

    finished = False
    try:
        for conn, log_ns, raw in reader.messages(all_conns):
            if stop is not None and stop():
                break
            counters.messages += 1
            cam = camera_of[conn.id]
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                stamp = stamp_ns(msg)
            except Exception as exc:  # corrupt or truncated serialization
                peek = _peek_stamp(raw, reader.is2)
                fail(BagMessageError(conn.topic, peek if peek is not None else log_ns,
                                     f'corrupt {conn.msgtype} message ({len(raw)} bytes): '
                                     f'{type(exc).__name__}: {exc}', recorded=peek is None), cam)
                continue
            for synced in sync.add(cam, stamp, (conn.topic, conn.msgtype, msg)):
                images, bad = [], False
                for k, (topic, msgtype, item) in enumerate(synced.items):
                    try:
                        image = decode_image_msg(item, msgtype)
                        if check is not None:
                            check(k, image, topic)
                    except ValueError as exc:
                        fail(BagMessageError(topic, synced.stamps_ns[k], str(exc)))
                        bad = True
                        break
                    images.append(image)
                if bad:
                    counters.skipped += 1
                    continue
                counters.groups += 1
                yield BagGroup(synced.stamp_ns, images, [int(s) for s in synced.stamps_ns])
        else:
            finished = True
    finally:  # also when the caller stops early (slots still pending then are not counted)
        counters.incomplete = sync.counters.incomplete + (sync.pending() if finished else 0)
        counters.skipped += sync.counters.skipped
