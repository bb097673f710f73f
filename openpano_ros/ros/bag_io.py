"""Image-group stamps and gyro streams from ROS bags (ROS-free, rosbags ``AnyReader``).

A group is the set of camera images sharing one identical header stamp; a stamp missing on some
camera topic is an incomplete group, counted and left out. Camera topics come from a Kalibr
camchain (``camN.rostopic``) or default to every image topic in the bag.

A recording that was cut off (torn MCAP, truncated sqlite3, no ``metadata.yaml``) is read up to
its last complete message and a damaged one around its damage (``ros.bag_recovery``), with one
warning saying how much was recovered and lost; a message that does not deserialize is skipped with
one line naming its topic and stamp, and counted. Replay groups in stamp order: ``ros.bag_groups``.
Longer than most modules: the reader with its recovery fallback, the camera connections and the
pose / gyro track readers are one API that every bag consumer imports.
"""
from __future__ import annotations

import re
import struct
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from openpano_ros.core.geometry.rig import camchain_rostopics
from openpano_ros.core.navigation.rig_poses import Mounting, PoseTrack, usable_nav_pose
from openpano_ros.ros.bag_recovery import RecoveredReader, Recovery, mcap_summary_damaged, storage_files
from openpano_ros.ros.cdr import pose_fields
from openpano_ros.ros.conversions import stamp_ns
from openpano_ros.ros.topics import root_name

IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
IMU_TYPE = 'sensor_msgs/msg/Imu'
POSE_TYPE = 'geometry_msgs/msg/PoseStamped'


@dataclass(frozen=True)
class GroupStamps:
    """Sorted stamps (ns) of complete groups, the camera topics used, incomplete-group count."""

    stamps_ns: list[int]
    topics: list[str]
    incomplete: int
    corrupt: int = 0  # messages that did not deserialize (skipped, each reported)


def camchain_topics(path: str | Path) -> list[str]:
    """``rostopic`` of cam0, cam1, ... in a Kalibr camchain YAML (bounded YAML; errors name file, camera, key),
    a relative one as a node in the root namespace records it (``pano/cam0/image_raw`` -> ``/pano/...``)."""
    return [root_name(topic) for topic in camchain_rostopics(path)]


_warned: set[tuple[str, str]] = set()


def warn_once(bag: str | Path, text: str) -> None:
    """One ``warning:`` line on stderr per bag and text in this process (a bag is opened more than once)."""
    key = (str(Path(bag).resolve()), text)
    if key not in _warned:
        _warned.add(key)
        print(f'warning: {text}', file=sys.stderr, flush=True)


class BagReader:
    """A bag's ``connections``, ``messages``, ``deserialize`` and ``is2``, as rosbags' ``AnyReader`` has
    them. ROS 1 bags and MCAP recordings (a folder, bare files, files without ``metadata.yaml``) are read
    by ``AnyReader``; sqlite3 files, and MCAP files it cannot open (torn, unclosed, damaged), by the
    storage scans of ``bag_recovery`` (sqlite3 by row id: its timestamp index may be damaged). A storage
    error while ``AnyReader`` reads resumes in the scan after the damage; one warning says what was
    recovered and what was lost (`lost`)."""

    def __init__(self, bag: str | Path, warn=None) -> None:
        self.bag = Path(bag)
        self._warn = warn or (lambda text: warn_once(self.bag, text))
        self._warned: set[str] = set()
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self._reader: AnyReader | RecoveredReader | None = None
        self._recovered: RecoveredReader | None = None  # opened when reading the indexed bag failed
        self.lost: list[tuple[int | None, int | None, int | None]] = []  # (messages, first, last log time)

    def warn(self, text: str) -> None:
        """Each warning once per reader (its messages may be read more than once)."""
        if text not in self._warned:
            self._warned.add(text)
            self._warn(text)

    def open(self) -> None:
        if not self.bag.exists():
            raise FileNotFoundError(f'bag not found: {self.bag}')
        if self.bag.suffix == '.bag':
            self._reader = AnyReader([self.bag], default_typestore=self.typestore)
            try:
                self._reader.open()
            except Exception as exc:  # rosbags' reader errors
                self._reader = None
                raise ValueError(f'cannot read bag {self.bag}: {exc}') from None
            return
        files = storage_files(self.bag)
        indexed = self.bag.is_file() or (self.bag / 'metadata.yaml').is_file()
        failure = None if indexed else 'no metadata.yaml (the recording was not closed)'
        if any(Path(f'{f}-wal').is_file() for f in files):
            failure = 'sqlite3 write-ahead log not merged (the recording was not closed)'
        elif any(mcap_summary_damaged(f) for f in files if f.suffix == '.mcap'):
            failure = 'its MCAP summary fails its CRC'
        elif files and all(f.suffix == '.mcap' for f in files):  # rosbags reads MCAP through its index
            reader = AnyReader([self.bag] if self.bag.is_dir() and indexed else files,
                               default_typestore=self.typestore)
            try:
                reader.open()
                self._reader = reader
                return
            except Exception as exc:  # rosbags' reader and storage errors
                failure = failure or f'{type(exc).__name__}: {str(exc).rstrip(".")}'
        recovered = RecoveredReader(self.bag, self.typestore)
        try:
            recovered.open()
        except Exception as exc:
            recovered.close()
            raise ValueError(f'cannot read bag {self.bag}: {failure or exc}') from None
        got = recovered.recovery
        self.lost = list(got.lost)
        if got.torn is not None or got.lost or failure is not None:
            why = '; '.join(w for w in (failure, got.torn and f'torn: {got.torn}') if w)
            self.warn(f'bag {self.bag}: {why + "; " if why else ""}{recovery_text(got)}')
        self._reader = recovered

    def _opened(self) -> AnyReader | RecoveredReader:
        if self._reader is None:
            raise RuntimeError(f'bag {self.bag} is not open')
        return self._reader

    @property
    def connections(self) -> list:
        return self._opened().connections

    @property
    def is2(self) -> bool:
        return self._opened().is2

    def messages(self, connections=None):
        """(connection, log time ns, serialized bytes); after a storage error of the indexed reader they
        resume from the storage files after the damage (one warning), else they end there (one warning)."""
        n, last, at_last = 0, None, 0
        reader = self._opened()
        try:
            for item in reader.messages(connections) if connections is not None else reader.messages():
                n, at_last, last = n + 1, at_last + 1 if item[1] == last else 1, item[1]
                yield item
            return
        except Exception as exc:  # a damaged storage file
            error = f'{type(exc).__name__}: {exc}'
        at = format_stamp(last) if last is not None else 'none'
        if isinstance(self._reader, RecoveredReader) or self.bag.suffix == '.bag':
            self.warn(f'bag {self.bag}: reading stopped after {n} messages (the last logged at {at}): {error}')
            return
        if self._recovered is None:
            recovered = RecoveredReader(self.bag, self.typestore)
            try:
                recovered.open()
            except Exception as exc:  # the storage files do not scan either: keep what came before
                recovered.close()
                self.warn(f'bag {self.bag}: reading stopped after {n} messages (the last logged at {at}): {error}; '
                          f'{type(exc).__name__}: {exc}')
                return
            self._recovered, self.lost = recovered, list(recovered.recovery.lost)
        self.warn(f'bag {self.bag}: {error.rstrip(".")} after {n} messages (the last logged at {at}); read on '
                  f'from its storage files: {recovery_text(self._recovered.recovery)}')
        wanted = {(c.topic, c.msgtype): c for c in (connections if connections is not None else self.connections)}
        for conn, log_ns, raw in self._recovered.messages(
                [c for c in self._recovered.connections if (c.topic, c.msgtype) in wanted]):
            if last is not None and (log_ns < last or (log_ns == last and at_last > 0)):
                at_last -= log_ns == last  # delivered before the error
                continue
            yield wanted[(conn.topic, conn.msgtype)], log_ns, raw

    def deserialize(self, raw, msgtype: str):
        return self._opened().deserialize(raw, msgtype)

    def close(self) -> None:
        for reader in (self._reader, self._recovered):
            if reader is not None:
                reader.close()
        self._reader = self._recovered = None

    def __enter__(self) -> BagReader:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def recovery_text(got: Recovery) -> str:
    """'recovered N complete messages, the last logged at T[; M messages lost (logged from A to B) in K damaged
    stretches]' of a storage scan."""
    last = format_stamp(got.last_ns) if got.last_ns is not None else 'none'
    text = f'recovered {got.messages} complete messages, the last logged at {last}'
    return text + (f'; {lost_text(got.lost)}' if got.lost else '')


def lost_text(lost: list[tuple[int | None, int | None, int | None]]) -> str:
    """'M messages lost (logged from A to B) in K damaged stretches' (M unknown where an index was damaged too)."""
    counts = [n for n, _, _ in lost]
    count = f'{sum(n for n in counts if n is not None)} messages' if None not in counts else 'messages'
    span = lost_span(lost)
    span = f' (logged from {format_stamp(span[0])} to {format_stamp(span[1])})' if span else ''
    return f'{count} lost{span} in {len(lost)} damaged stretch{"es" if len(lost) > 1 else ""}'


def lost_span(lost: list[tuple[int | None, int | None, int | None]]) -> list[int] | None:
    """[first, last] log time of the damaged stretches, None when none (or no time is known)."""
    times = [t for _, a, b in lost for t in (a, b) if t is not None]
    return [min(times), max(times)] if times else None


def _open(bag: str | Path) -> BagReader:
    return BagReader(bag)


def corrupt_message(reader: BagReader, conn, log_ns: int, raw, exc: Exception) -> BagMessageError:
    peek = peek_stamp(raw, reader.is2)
    return BagMessageError(conn.topic, peek if peek is not None else log_ns,
                           f'corrupt {conn.msgtype} message ({len(raw)} bytes): {type(exc).__name__}: {exc}',
                           recorded=peek is None)


def _report(bag: str | Path, err: BagMessageError) -> None:
    print(f'bag {bag}: {err} (skipped)', file=sys.stderr, flush=True)


def read_group_stamps(bag: str | Path, topics: list[str] | None = None, on_error=None) -> GroupStamps:
    """Group stamps of ``topics`` (default: every Image / CompressedImage topic). A message that does
    not deserialize is counted in ``corrupt`` and passed to ``on_error(BagMessageError)`` (default: one
    line on stderr)."""
    on_error = on_error or (lambda err: _report(bag, err))
    corrupt = 0
    with _open(bag) as reader:
        images = [c for c in reader.connections if c.msgtype in IMAGE_TYPES]
        wanted = sorted({c.topic for c in images}) if topics is None else list(topics)
        missing = sorted(set(wanted) - {c.topic for c in images})
        if not wanted:
            raise ValueError(f'bag {bag} has no sensor_msgs Image/CompressedImage topic')
        if missing:
            raise ValueError(f'bag {bag} lacks the camera image topics {missing}')
        seen: dict[int, set[str]] = defaultdict(set)
        for conn, log_ns, raw in reader.messages([c for c in images if c.topic in wanted]):
            try:
                seen[stamp_ns(reader.deserialize(raw, conn.msgtype))].add(conn.topic)
            except Exception as exc:  # corrupt serialization
                corrupt += 1
                on_error(corrupt_message(reader, conn, log_ns, raw, exc))
    complete = sorted(s for s, got in seen.items() if len(got) == len(wanted))
    return GroupStamps(complete, wanted, len(seen) - len(complete), corrupt)


def read_imu(bag: str | Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps (s) and angular velocity (N, 3) rad/s of a sensor_msgs/Imu topic."""
    with _open(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic and c.msgtype == IMU_TYPE]
        if not conns:
            raise ValueError(f'bag {bag}: no sensor_msgs/msg/Imu topic {topic}')
        t, w = [], []
        for conn, log_ns, raw in reader.messages(conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # corrupt serialization
                _report(bag, corrupt_message(reader, conn, log_ns, raw, exc))
                continue
            t.append(stamp_ns(msg) * 1e-9)
            velocity = msg.angular_velocity  # pyright: ignore[reportAttributeAccessIssue]  # rosbags: an Imu
            w.append((velocity.x, velocity.y, velocity.z))
    order = np.argsort(t, kind='stable')
    return np.array(t)[order], np.array(w, float).reshape(-1, 3)[order]


def read_poses(bag: str | Path, topic: str) -> tuple[list[tuple[int, np.ndarray, np.ndarray]], int]:
    """(header stamp ns, position, quaternion x, y, z, w) of the geometry_msgs/PoseStamped messages
    on `topic` in stamp order ([] where the bag has no such topic), and how many were left out: a
    corrupt message (one line each) or a pose that is not finite or not a unit quaternion (one line
    for the first). A relative `topic` is the root namespace's (`pano/nav/pose` -> `/pano/nav/pose`)."""
    poses, rejected, topic = [], 0, root_name(topic)
    with _open(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic and c.msgtype == POSE_TYPE]
        other = sorted({c.msgtype for c in reader.connections if c.topic == topic} - {POSE_TYPE})
        if other:
            warn_once(bag, f'bag {bag}: {topic} is {", ".join(other)}, not {POSE_TYPE}: its poses are not read')
        for conn, log_ns, raw in reader.messages(conns) if conns else ():  # no connections: messages() reads all
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # corrupt serialization
                rejected += 1
                _report(bag, corrupt_message(reader, conn, log_ns, raw, exc))
                continue
            position, quaternion = pose_fields(msg)
            if not usable_nav_pose(position, quaternion):
                rejected += 1
                if rejected == 1:
                    _report(bag, BagMessageError(topic, stamp_ns(msg), f'pose {position.tolist()}, orientation '
                                                 f'{quaternion.tolist()}: not finite or not a unit quaternion'))
                continue
            poses.append((stamp_ns(msg), position, quaternion))
    return sorted(poses, key=lambda p: p[0]), rejected


def read_pose_track(bag: str | Path, topic: str, mounting: Mounting) -> tuple[PoseTrack, int]:
    """The rig's poses of the bag's `topic` (the FLU body's, nav_bridge's /pano/nav/pose) through
    `mounting`, and how many `read_poses` left out; an empty track where `topic` is '' or absent."""
    poses, rejected = read_poses(bag, topic) if topic else ([], 0)
    return PoseTrack(None, poses=[(stamp, mounting.rig_pose(q, p)) for stamp, p, q in poses]), rejected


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
class ReadCounters:
    """What the group reader saw; `incomplete` includes the slots pending at the end of the bag."""

    messages: int = 0
    groups: int = 0  # complete, decoded groups yielded
    incomplete: int = 0
    skipped: int = 0  # groups left out because one of their messages was unusable
    late: int = 0  # stamps that came only after later groups had gone (out of order): not grouped
    implausible: int = 0  # stamps outside the synchronizer's plausibility window (max_future_s)
    errors: int = 0
    errors_by_topic: dict[str, int] | None = None
    jumps: int = 0  # stamp jumps of the whole rig: a new epoch each
    reorder_depth: int = 0  # messages held to pass them on in stamp order (0: stored in stamp order)
    lost: int = 0  # messages lost to damaged storage (where an index still counted them)
    lost_span_ns: list[int] | None = None  # first and last log time of what was lost

    def as_dict(self) -> dict:
        return {'messages': self.messages, 'groups': self.groups, 'incomplete': self.incomplete,
                'skipped': self.skipped, 'late': self.late, 'implausible': self.implausible, 'errors': self.errors,
                'errors_by_topic': dict(self.errors_by_topic or {}), 'jumps': self.jumps,
                'reorder_depth': self.reorder_depth, 'lost': self.lost, 'lost_span_ns': self.lost_span_ns}


def open_bag(bag: str | Path) -> BagReader:
    """An (unopened) :class:`BagReader` of a rosbag2 folder (sqlite3 / MCAP), an ``.mcap`` / ``.db3`` or a
    ROS 1 ``.bag`` file."""
    return _open(bag)


def opened_bag(bag: str | Path) -> BagReader:
    """The opened :class:`BagReader` of `bag`; ValueError names the bag and why it cannot be read."""
    reader = open_bag(bag)
    try:
        reader.open()
    except Exception as exc:
        raise ValueError(f'cannot read bag {bag}: {exc}') from None
    return reader


def is_bag(path: str | Path) -> bool:
    """A rosbag2 folder (metadata.yaml; or none, as an unclosed or copied recording leaves it, and the
    storage files of one recording: files named after the folder as rosbag2 names them, a single
    ``.mcap`` / ``.db3``, or the splits ``<name>_<N>`` of one name, and no bag folders beside them), a
    ROS 1 ``.bag`` or a bare ``.mcap`` / ``.db3`` file."""
    path = Path(path)
    if path.is_file():
        return path.suffix in ('.bag', '.mcap', '.db3')
    if not path.is_dir():
        return False
    if (path / 'metadata.yaml').is_file():
        return True
    files = storage_files(path)
    if not files or any(p.is_dir() and is_bag(p) for p in path.iterdir()):
        return False
    split = all(re.search(r'_\d+$', f.stem) for f in files) and len({re.sub(r'_\d+$', '', f.stem) for f in files}) == 1
    return len(files) == 1 or split or any(f.stem == path.name or f.stem.startswith(f'{path.name}_') for f in files)


def find_bags(folder: str | Path) -> list[Path]:
    """The bags directly inside a folder (rosbag2 folders, ``.bag`` and ``.mcap`` files), sorted."""
    return sorted(p for p in Path(folder).iterdir() if is_bag(p))


def resolve_camera_connections(reader: BagReader, topics: list[str], bag: str | Path = '') -> list[list]:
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


def peek_stamp(raw: bytes | memoryview, cdr: bool = True) -> int | None:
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
