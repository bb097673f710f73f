"""Image-group stamps and gyro streams from ROS bags (ROS-free, rosbags ``AnyReader``).

A group is the set of camera images sharing one identical header stamp; a stamp missing on some
camera topic is an incomplete group, counted and left out. Camera topics come from a Kalibr
camchain (``camN.rostopic``) or default to every image topic in the bag.

A recording that was cut off (torn MCAP, truncated sqlite3, no ``metadata.yaml``) is read up to
its last complete message and a damaged one around its damage (``ros.bag_recovery``), with one
warning saying how much was recovered and lost; a message that does not deserialize is skipped with
one line naming its topic and stamp, and counted. Replay groups are formed in stamp order whatever
the storage order (:func:`iter_image_groups`).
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
from openpano_ros.core.pipeline.group import Group
from openpano_ros.ros.bag_recovery import RecoveredReader, Recovery, mcap_summary_damaged, storage_files
from openpano_ros.ros.conversions import compressed_size, pose_fields, stamp_ns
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

    @property
    def connections(self) -> list:
        return self._reader.connections

    @property
    def is2(self) -> bool:
        return self._reader.is2

    def messages(self, connections=None):
        """(connection, log time ns, serialized bytes); after a storage error of the indexed reader they
        resume from the storage files after the damage (one warning), else they end there (one warning)."""
        n, last, at_last = 0, None, 0
        try:
            for item in self._reader.messages(connections) if connections is not None else self._reader.messages():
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
        return self._reader.deserialize(raw, msgtype)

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
    count = f'{sum(counts)} messages' if None not in counts else 'messages'
    span = lost_span(lost)
    span = f' (logged from {format_stamp(span[0])} to {format_stamp(span[1])})' if span else ''
    return f'{count} lost{span} in {len(lost)} damaged stretch{"es" if len(lost) > 1 else ""}'


def lost_span(lost: list[tuple[int | None, int | None, int | None]]) -> list[int] | None:
    """[first, last] log time of the damaged stretches, None when none (or no time is known)."""
    times = [t for _, a, b in lost for t in (a, b) if t is not None]
    return [min(times), max(times)] if times else None


def _open(bag: str | Path) -> BagReader:
    return BagReader(bag)


def _corrupt(reader: BagReader, conn, log_ns: int, raw, exc: Exception) -> BagMessageError:
    peek = _peek_stamp(raw, reader.is2)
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
                on_error(_corrupt(reader, conn, log_ns, raw, exc))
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
                _report(bag, _corrupt(reader, conn, log_ns, raw, exc))
                continue
            t.append(stamp_ns(msg) * 1e-9)
            w.append((msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z))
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
                _report(bag, _corrupt(reader, conn, log_ns, raw, exc))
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


def estimate_groups(reader: BagReader, connections: list[list]) -> int:
    """Upper bound on the number of groups: the fewest messages of one camera topic."""
    return min(sum(c.msgcount for c in conns) for conns in connections) if connections else 0


REORDER_MAX_BYTES = 512 << 20  # messages held to restore stamp order; beyond this the oldest goes on (may be late)
MIN_EPOCH_GROUPS = 3  # a stretch of stamps is an epoch when most cameras have this many messages in it


@dataclass(frozen=True)
class StampPlan:
    """A first pass over the stamps: the messages (storage index) whose stamps lie in no epoch, how many
    messages a buffer must hold to pass the rest on in stamp order, and the jumps between epochs."""

    stamps: list[int | None]
    implausible: frozenset[int]
    depth: int
    jumps: int


def reorder_depth(stamps: list[int]) -> int:
    """The most messages stored before one that have later stamps than it (a Fenwick tree over stamp ranks)."""
    if all(a <= b for a, b in zip(stamps, stamps[1:])):
        return 0
    ranks = {s: r for r, s in enumerate(sorted(set(stamps)), 1)}
    tree = [0] * (len(ranks) + 1)
    depth = 0
    for n, stamp in enumerate(stamps):
        i = rank = ranks[stamp]
        not_later = 0
        while i:
            not_later, i = not_later + tree[i], i & (i - 1)
        depth = max(depth, n - not_later)
        while rank < len(tree):
            tree[rank], rank = tree[rank] + 1, rank + (rank & -rank)
    return depth


def plan_stamps(stamps: list[int | None], cameras: list[int], n_cameras: int, window_ns: int) -> StampPlan:
    """Epochs are the stretches of the sorted stamps split where they jump by more than `window_ns` (or
    four frame periods, the median step of a camera's stamps, where that is longer; 0: no split): the
    longest stretch, and every one where most cameras have MIN_EPOCH_GROUPS messages or more. The
    messages of the other stretches are implausible."""
    known = sorted((s, cameras[i], i) for i, s in enumerate(stamps) if s is not None)
    steps = []
    for camera in range(n_cameras):
        own = [s for s, cam, _ in known if cam == camera]
        steps += [b - a for a, b in zip(own, own[1:]) if b > a]
    gap = max(window_ns, 4 * int(np.median(steps))) if window_ns > 0 and steps else None
    cuts = [k for k in range(1, len(known)) if gap is not None and known[k][0] - known[k - 1][0] > gap]
    stretches = [known[a:b] for a, b in zip([0, *cuts], [*cuts, len(known)])]
    longest = max(stretches, key=len, default=[])
    implausible: set[int] = set()
    epochs = 0
    for stretch in stretches:
        per_camera = np.bincount([cam for _, cam, _ in stretch], minlength=n_cameras)
        if stretch is longest or 2 * int(np.sum(per_camera >= MIN_EPOCH_GROUPS)) > n_cameras:
            epochs += 1
        else:
            implausible.update(i for _, _, i in stretch)
    kept = [s for i, s in enumerate(stamps) if s is not None and i not in implausible]
    return StampPlan(stamps, frozenset(implausible), reorder_depth(kept), max(epochs - 1, 0))


def iter_image_groups(reader: BagReader, topics: list[str], connections: list[list], *,
                      tolerance_ns: int = 0, max_pending: int = 10, on_error=None,
                      check=None, counters: ReadCounters | None = None, stop=None, max_future_s: float = 1.0):
    """Yield complete :class:`Group` s (header stamp of camera 0, RGB images) in stamp order from an
    opened reader, memory bounded by ``max_pending`` and REORDER_MAX_BYTES.

    A first pass reads the header stamps (no decoding; :func:`plan_stamps`): stamps in no epoch (beyond
    ``max_future_s`` of the rest, on too few cameras to be a jump of the rig) are left out and counted
    implausible, and the messages are passed on in stamp order through a buffer just deep enough for
    the bag's storage order. Messages are kept serialized until passed on, then parsed (not decoded)
    until their group is complete; older incomplete slots are evicted (counted). ``on_error(BagMessageError)``
    is called for a message that does not deserialize or decode (its group is skipped);
    ``check(camera, shape, topic)`` may raise ValueError for images that do not fit the rig: it sees the
    (height, width) an Image or the PNG/JPEG header declares before anything is decoded, then the decoded
    shape. ``stop()`` -> True ends the reading early.
    """
    import heapq

    from openpano_ros.core.pipeline.group_sync import GroupSynchronizer

    counters = counters if counters is not None else ReadCounters()
    counters.errors_by_topic = counters.errors_by_topic if counters.errors_by_topic is not None else {}
    camera_of = {conn.id: i for i, conns in enumerate(connections) for conn in conns}
    all_conns = [conn for conns in connections for conn in conns]
    sync = GroupSynchronizer(len(topics), max_pending, int(tolerance_ns), camera_timeout_s=0.0, max_future_s=0.0)

    def fail(err: BagMessageError, camera: int | None = None) -> None:
        counters.errors += 1
        counters.errors_by_topic[err.topic] = counters.errors_by_topic.get(err.topic, 0) + 1
        if camera is not None and err.stamp_ns is not None and not err.recorded:
            sync.reject(camera, err.stamp_ns)
        if on_error is not None:
            on_error(err)

    def deliver(conn, log_ns: int, raw):
        cam = camera_of[conn.id]
        try:
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = stamp_ns(msg)
        except Exception as exc:  # corrupt or truncated serialization
            fail(_corrupt(reader, conn, log_ns, raw, exc), cam)
            return
        for synced in sync.add(cam, stamp, (conn.topic, conn.msgtype, msg)):
            images = []
            for k, (topic, msgtype, item) in enumerate(synced.items):
                try:
                    if check is not None:  # the declared size, before decoding allocates it
                        compressed = msgtype.endswith('CompressedImage')
                        width, height = compressed_size(item.data) if compressed else (item.width, item.height)
                        check(k, (int(height), int(width)), topic)
                    image = decode_image_msg(item, msgtype)
                    if check is not None:
                        check(k, image.shape, topic)
                except ValueError as exc:
                    fail(BagMessageError(topic, synced.stamps_ns[k], str(exc)))
                    counters.skipped += 1
                    break
                images.append(image)
            else:
                counters.groups += 1
                yield Group(synced.stamp_ns, images, stamps_ns=[int(s) for s in synced.stamps_ns])

    stamps, cameras = [], []
    for conn, _, raw in reader.messages(all_conns):
        if stop is not None and stop():
            return
        stamps.append(_peek_stamp(raw, reader.is2))
        cameras.append(camera_of[conn.id])
    plan = plan_stamps(stamps, cameras, len(topics), round(max_future_s * 1e9))
    counters.reorder_depth, counters.jumps = plan.depth, plan.jumps
    counters.lost, counters.lost_span_ns = sum(n or 0 for n, _, _ in reader.lost), lost_span(reader.lost)
    held: list[tuple[int, int, object, int, object]] = []  # (stamp, storage index, connection, log time, raw)
    held_bytes, finished, implausible = 0, False, 0
    try:
        for index, (conn, log_ns, raw) in enumerate(reader.messages(all_conns)):
            if stop is not None and stop():
                break
            counters.messages += 1
            stamp = plan.stamps[index] if index < len(plan.stamps) else None
            if index in plan.implausible:
                implausible += 1
                continue
            if stamp is None:  # no readable header stamp: passed on as it comes (it will not deserialize)
                yield from deliver(conn, log_ns, raw)
                continue
            heapq.heappush(held, (stamp, index, conn, log_ns, raw))
            held_bytes += len(raw)
            while len(held) > plan.depth or held_bytes > REORDER_MAX_BYTES:
                _, _, conn, log_ns, raw = heapq.heappop(held)
                held_bytes -= len(raw)
                yield from deliver(conn, log_ns, raw)
        else:
            while held:
                _, _, conn, log_ns, raw = heapq.heappop(held)
                yield from deliver(conn, log_ns, raw)
            finished = True
    finally:  # also when the caller stops early (slots still pending then are not counted)
        counters.incomplete = sync.counters.incomplete + (sync.pending() if finished else 0)
        counters.skipped += sync.counters.skipped
        counters.late = sync.counters.late_groups
        counters.implausible = implausible
